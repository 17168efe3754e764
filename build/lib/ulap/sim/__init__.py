"""Embedded benchmarks behind one interface (benchmark.py) and registry (registry.py): robosuite 1.5
Panda tasks (robosuite_tasks.py, robosuite_env.py's SimEnv, robosuite_backend.py), MetaWorld
(metaworld_env.py) and SO-101 pick-and-place (so101_env.py); fast offscreen rendering (render.py),
seeded disturbances and the dynamic variant's drift (disturbances.py), initial-state sets
(initial_states.py). Importing a submodule that needs MuJoCo selects EGL unless MUJOCO_GL is set."""
import os as _os

_os.environ.setdefault("MUJOCO_GL", "egl")
_os.environ.setdefault("PYOPENGL_PLATFORM", _os.environ["MUJOCO_GL"])
