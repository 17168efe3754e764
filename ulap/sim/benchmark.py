"""The benchmark interface the rest of the code depends on (the backends: ulap/sim/registry.py).

A benchmark (robosuite, MetaWorld, SO-101) names tasks grouped into suites; each task builds a
`BenchmarkEnv`: a MuJoCo scene with a deterministic `reset(seed)`, a `step(action)` in the
benchmark's own action layout, observations with the project's keys (ulap/io/observation.py), a
success test, and what a chunked privileged teacher needs: privileged state in the observation,
an exact `snapshot()`/`restore()` and `sim_step()` to plan H steps ahead. The teachers themselves
are policies (paper §3: a chunk of H actions is executed open loop), so they live in
ulap/policies/benchmark_teachers.py (`make_teacher(env, H)`; ulap.policies depends on ulap.sim,
not the other way round). Seeded disturbances (ulap/sim/disturbances.py) act through the env's
object hooks, so every backend gets them the same way, in training rollouts as in evaluation.

    from ulap.policies.benchmark_teachers import make_teacher
    from ulap.sim.registry import get_benchmark
    env = get_benchmark("metaworld").make_env("pick-place-v3", camera_size=224)
    obs = env.reset(seed=7)
    teacher = make_teacher(env, chunk_length=16)
    teacher.reset(env.task.id, 7)
    chunk = teacher.act(env.observe(images=False))   # float32 [16, env.action.dim]

"""
from __future__ import annotations

import abc
import difflib
import os
from dataclasses import dataclass, field

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import mujoco

from ulap.io.observation import IMAGE, WRIST_IMAGE
from ulap.sim.disturbances import DisturbanceRun, Disturbances
from ulap.sim.render import CameraRenderer, RenderSettings, check_size

DEFAULT_PLACEMENT = "id"


def closest_error(kind: str, name, valid) -> ValueError:
    """One-line ValueError naming the closest valid name (difflib) and the valid names."""
    valid = sorted(str(v) for v in valid)
    close = difflib.get_close_matches(str(name), valid, n=1, cutoff=0.5)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    listed = ", ".join(valid) if len(valid) <= 12 else ", ".join(valid[:12]) + f", ... ({len(valid)} in all)"
    return ValueError(f"unknown {kind} {name!r}{hint}; valid {kind}s: {listed}")


# ---- small descriptions ---------------------------------------------------------------------
@dataclass(frozen=True)
class TaskInfo:
    benchmark: str
    id: str
    suite: str              # the task's primary suite (difficulty group for MetaWorld)
    index: int              # position of the task within `suite`
    instruction: str        # one-line language instruction (PROMPT)
    max_steps: int          # episode step limit in control steps


@dataclass(frozen=True)
class CameraSpec:
    primary: str            # camera name behind IMAGE
    wrist: str              # camera name behind WRIST_IMAGE
    size: int               # square image side (pixels)

    def name(self, view: str) -> str:
        """Camera name of a view key (IMAGE / WRIST_IMAGE), or a camera name passed through."""
        return {IMAGE: self.primary, WRIST_IMAGE: self.wrist}.get(view, view)


@dataclass(frozen=True)
class ActionLayout:
    """Which action dims mean what; all deltas are in the benchmark's normalised units."""
    dim: int
    position: tuple[int, ...]     # end-effector position delta dims (x, y, z)
    rotation: tuple[int, ...]     # end-effector rotation delta dims (axis-angle), may be empty
    gripper: tuple[int, ...]      # gripper command dims
    low: tuple[float, ...]
    high: tuple[float, ...]
    gripper_close: float          # the gripper value that closes (robosuite/MetaWorld +1, SO-101 0)
    position_scale_m: float       # metres per unit position delta per control step (nominal)

    def __post_init__(self):
        dims = self.position + self.rotation + self.gripper
        if sorted(dims) != list(range(self.dim)) or len(self.low) != self.dim or len(self.high) != self.dim:
            raise ValueError(f"ActionLayout: position/rotation/gripper dims must partition range({self.dim}) "
                             f"and low/high have {self.dim} values, got {dims}, {len(self.low)}, {len(self.high)}")

    def clip(self, action: np.ndarray) -> np.ndarray:
        return np.clip(action, np.asarray(self.low), np.asarray(self.high))

    def check(self, action, where: str) -> np.ndarray:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (self.dim,) or not np.all(np.isfinite(a)):
            raise ValueError(f"{where}: expected {self.dim} finite values, got shape {a.shape}")
        return a


@dataclass(frozen=True)
class InitialState:
    """One initial condition: what `reset(seed, placement)` builds, and the flat vector that the
    train/eval disjointness audit (ulap/sim/initial_states.py audit_disjoint) compares."""
    seed: int
    placement: str
    vector: np.ndarray = field(repr=False)


# ---- rendering ------------------------------------------------------------------------------
class SceneRenderer(CameraRenderer):
    """CameraRenderer (fast settings, context handling) with the visible geom groups, shadows and
    the cameras mounted upside down in the model (their frames are turned 180° to be upright:
    a 180° turn, not a row flip, so the image stays a true, unmirrored camera view)."""

    def __init__(self, model: mujoco.MjModel, size: int, settings: RenderSettings, *,
                 geomgroups: tuple[int, ...] = (1, 1, 1, 0, 0, 0), shadows: bool = False,
                 rotate180: tuple[str, ...] = ()):
        super().__init__(model, size, settings)
        for i, on in enumerate(geomgroups):
            self._opt.geomgroup[i] = int(on)
        # a shadow-casting light costs ~40 ms per frame on llvmpipe (measured)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = int(shadows)
        self.rotate180 = frozenset(rotate180)

    def render_raw(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        """The frame as the camera's own axes give it (GL rows already put top first)."""
        return super().render(data, camera)

    def render(self, data: mujoco.MjData, camera: str) -> np.ndarray:
        img = super().render(data, camera)
        return np.ascontiguousarray(img[::-1, ::-1]) if camera in self.rotate180 else img


def project(model: mujoco.MjModel, data: mujoco.MjData, camera: str, point, size: int,
            rotate180: bool = False) -> tuple[float, float]:
    """(row, col) of a world point in an upright size x size frame of a fixed or tracking camera
    (pinhole model with the camera's fovy; MuJoCo cameras look along their -z, y up)."""
    cid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    if cid < 0:
        raise ValueError(f"project: the model has no camera {camera!r}")
    rot = data.cam_xmat[cid].reshape(3, 3)
    pc = rot.T @ (np.asarray(point, dtype=np.float64) - data.cam_xpos[cid])
    f = 0.5 * size / np.tan(np.deg2rad(model.cam_fovy[cid]) / 2)
    col = size / 2 + f * pc[0] / -pc[2]
    row = size / 2 - f * pc[1] / -pc[2]
    return (size - row, size - col) if rotate180 else (row, col)


# ---- disturbance hooks for one free-joint object ----------------------------------------------
class FreeObject:
    """Position/velocity access to one free-joint body (the disturbance hooks of a backend)."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, body: int):
        jnt = int(model.body_jntadr[body])
        if jnt < 0 or model.jnt_type[jnt] != mujoco.mjtJoint.mjJNT_FREE:
            raise ValueError(f"FreeObject: body {body} has no free joint")
        self.model, self.data, self.body = model, data, int(body)
        self.qpos = int(model.jnt_qposadr[jnt])
        self.qvel = int(model.jnt_dofadr[jnt])
        self.geoms = {g for g in range(model.ngeom) if model.geom_bodyid[g] == body}

    def position(self) -> np.ndarray:
        return np.array(self.data.qpos[self.qpos:self.qpos + 3])

    def set_position(self, xyz) -> None:
        self.data.qpos[self.qpos:self.qpos + 3] = np.asarray(xyz, dtype=np.float64)

    def set_velocity(self, v) -> None:
        """Linear velocity (m/s, world); the spin is zeroed."""
        self.data.qvel[self.qvel:self.qvel + 3] = np.asarray(v, dtype=np.float64)
        self.data.qvel[self.qvel + 3:self.qvel + 6] = 0.0

    def touches(self, geoms: set[int]) -> bool:
        d = self.data
        for i in range(d.ncon):
            g1, g2 = int(d.contact[i].geom1), int(d.contact[i].geom2)
            if (g1 in self.geoms and g2 in geoms) or (g2 in self.geoms and g1 in geoms):
                return True
        return False


def free_bodies(model: mujoco.MjModel) -> list[int]:
    return [b for b in range(model.nbody) if model.body_jntadr[b] >= 0
            and model.jnt_type[model.body_jntadr[b]] == mujoco.mjtJoint.mjJNT_FREE]


# ---- the env interface ----------------------------------------------------------------------
class BenchmarkEnv(abc.ABC):
    """One task of one benchmark. Subclasses implement the `_`-methods; this base applies the
    seeded disturbances around `_step` (nothing changes when they are off)."""

    benchmark: str
    task: TaskInfo
    cameras: CameraSpec
    action: ActionLayout
    state_dim: int                   # STATE (proprioception) length
    control_hz: float
    render_settings: RenderSettings  # fast offscreen settings (ulap/sim/render.py)
    placements: tuple[str, ...] = (DEFAULT_PLACEMENT,)

    def __init__(self, disturbances: Disturbances | None = None):
        self.disturbances = disturbances if disturbances is not None and disturbances.enabled else None
        self._dist_run: DisturbanceRun | None = None
        self.seed: int | None = None
        self.placement: str = DEFAULT_PLACEMENT
        self.steps = 0
        self.commanded: list[np.ndarray] = []   # this episode's actions as passed to step()

    # -- episode control
    def reset(self, seed: int, placement: str = DEFAULT_PLACEMENT) -> dict:
        """Start an episode whose randomness derives from (seed, placement) only; obs without images."""
        if placement not in self.placements:
            raise closest_error(f"{self.benchmark} placement", placement, self.placements)
        seed = int(seed)
        self._reset(seed, placement)
        self.seed, self.placement, self.steps = seed, placement, 0
        self.commanded = []
        self._dist_run = (DisturbanceRun(self.disturbances, seed, 1.0 / self.control_hz, self.action)
                          if self.disturbances is not None else None)
        return self.observe(images=False)

    def step(self, action) -> None:
        """One control step with an action in `self.action`'s layout (clipped to its bounds)."""
        if self.seed is None:
            raise RuntimeError(f"{type(self).__name__}.step: call reset(seed) first")
        a = self.action.check(action, f"{type(self).__name__}.step")
        self.commanded.append(a.astype(np.float32))  # as the policy sent it (teachers resync on it)
        if self._dist_run is not None:
            a = self._dist_run.before_step(self, self.steps, a)
        self._step(self.action.clip(a))
        self.steps += 1

    @property
    def max_steps(self) -> int:
        return self.task.max_steps

    @property
    def disturbance_events(self) -> list[dict]:
        """What the disturbances did this episode ({"step", "kind", ...}); empty when off."""
        return list(self._dist_run.events) if self._dist_run is not None else []

    @abc.abstractmethod
    def _reset(self, seed: int, placement: str) -> None: ...

    @abc.abstractmethod
    def _step(self, action: np.ndarray) -> None: ...

    @abc.abstractmethod
    def success(self) -> bool:
        """The task's success test at the current step."""

    @abc.abstractmethod
    def observe(self, images: bool = True) -> dict:
        """{IMAGE, WRIST_IMAGE (upright uint8, only when images), STATE float32 [state_dim],
        PROMPT, TASK, PRIVILEGED (dict of arrays, for teachers only)}."""

    @abc.abstractmethod
    def render(self, view: str) -> np.ndarray:
        """Upright uint8 [s, s, 3] frame of a view key (IMAGE / WRIST_IMAGE) or a camera name."""

    @abc.abstractmethod
    def physics(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        """The raw MuJoCo model and data (tools and tests; call mj_forward after editing data)."""

    @abc.abstractmethod
    def get_state(self) -> np.ndarray:
        """Flattened simulator state (float64) for bit-exact comparisons."""

    # -- initial states
    @abc.abstractmethod
    def sample_initial_state(self, seed: int, placement: str = DEFAULT_PLACEMENT) -> InitialState:
        """The initial condition `reset(seed, placement)` builds (robosuite: computed by a reset)."""

    @abc.abstractmethod
    def init_vector(self) -> np.ndarray:
        """The current episode's audit vector (equal to sample_initial_state(seed, placement).vector)."""

    # -- planning ahead (chunked teachers, ulap/policies/benchmark_teachers.py)
    def sim_step(self, action) -> None:
        """One control step for planning: no disturbances, no step count, no `commanded` entry."""
        self._step(self.action.clip(self.action.check(action, f"{type(self).__name__}.sim_step")))

    def snapshot(self):
        """An exact copy of everything a step changes (restore() brings it back bit for bit)."""
        raise NotImplementedError(f"{self.benchmark}: no exact snapshot (its teacher re-plans from state)")

    def restore(self, snap) -> None:
        raise NotImplementedError(f"{self.benchmark}: no exact snapshot (its teacher re-plans from state)")

    # -- disturbance hooks (None / no-ops where the task has no free object)
    def object_position(self) -> np.ndarray | None:
        return None

    def set_object_position(self, xyz) -> None:
        return None

    def set_object_velocity(self, v) -> None:
        return None

    def object_held(self) -> bool:
        """True while the gripper holds or touches the object (disturbances then leave it alone)."""
        return False

    def object_resting(self) -> bool:
        """True while the object lies on its support surface."""
        return True

    def close(self) -> None:
        return None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---- benchmarks -----------------------------------------------------------------------------
class Benchmark(abc.ABC):
    name: str
    placements: tuple[str, ...] = (DEFAULT_PLACEMENT,)
    action: ActionLayout                 # every task of a backend acts through one layout

    @abc.abstractmethod
    def suites(self) -> dict[str, tuple[str, ...]]:
        """Suite name -> ordered task ids (a task's index is its position in its primary suite)."""

    @abc.abstractmethod
    def _tasks(self) -> dict[str, TaskInfo]: ...

    @abc.abstractmethod
    def _make_env(self, task: TaskInfo, camera_size: int, disturbances: Disturbances | None,
                  render: RenderSettings | None) -> BenchmarkEnv:
        """Build the env; render None means the backend's fast defaults."""

    def task_ids(self) -> list[str]:
        return sorted(self._tasks())

    def task(self, task: str) -> TaskInfo:
        tasks = self._tasks()
        if task in tasks:
            return tasks[task]
        raise closest_error(f"{self.name} task", task, tasks)

    def action_layout(self, task: str) -> ActionLayout:
        """The task's action layout, known without building its simulator."""
        self.task(task)
        return self.action

    def suite(self, suite: str) -> tuple[str, ...]:
        s = self.suites()
        if suite in s:
            return s[suite]
        raise closest_error(f"{self.name} suite", suite, s)

    def make_env(self, task: str, camera_size: int = 224, *, disturbances: Disturbances | None = None,
                 render: RenderSettings | None = None) -> BenchmarkEnv:
        info = self.task(task)
        return self._make_env(info, check_size(camera_size), disturbances, render)


STATE_KIND = mujoco.mjtState.mjSTATE_INTEGRATION


class MujocoBenchmarkEnv(BenchmarkEnv):
    """What the gym-wrapped MuJoCo backends (MetaWorld, SO-101) share: `model`/`data` are the
    simulator, `_renderer` the offscreen renderer (or None), `_success` the last step's success flag."""

    def success(self) -> bool:
        return self._success

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def physics(self):
        return self.model, self.data

    def get_state(self) -> np.ndarray:
        """The integration state (mjSTATE_INTEGRATION) as one flat vector."""
        out = np.empty(mujoco.mj_stateSize(self.model, STATE_KIND))
        mujoco.mj_getState(self.model, self.data, out, STATE_KIND)
        return out
