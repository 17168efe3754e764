"""robosuite 1.5 (Panda) behind the benchmark interface: an adapter over ulap.sim.robosuite_env.SimEnv,
whose behaviour and outputs it leaves unchanged (with disturbances off, reset/step/observe/render
are SimEnv's own calls). Its teacher is ulap.policies.robosuite_teacher.Teacher, which re-plans from the
privileged state and needs no snapshot (ulap/policies/benchmark_teachers.py wraps it).

Suites: `static` (lift, stack, pick_place_can) and `dynamic` (lift_moving, the drifting-cube
variant of paper §4.5, whose drift is SimEnv's own, ulap/sim/disturbances.py). The audit vector of
an initial state is the flattened MuJoCo state right after reset, as in ulap/sim/initial_states.py
(computed by a reset: robosuite places objects inside its reset).
"""
from __future__ import annotations

import numpy as np

from ulap.io.observation import IMAGE, PRIVILEGED, WRIST_IMAGE
from ulap.sim.benchmark import (
    Benchmark,
    BenchmarkEnv,
    CameraSpec,
    FreeObject,
    InitialState,
    TaskInfo,
)
from ulap.sim.disturbances import Disturbances
from ulap.sim.robosuite_env import ACTION, CAMERAS, STATE_DIM, PhysicsSettings, SimEnv
from ulap.sim.render import RenderSettings
from ulap.sim.robosuite_tasks import TASKS

SUITES: dict[str, tuple[str, ...]] = {
    "static": ("lift", "stack", "pick_place_can"),
    "dynamic": ("lift_moving",),
}
# the 7-D OSC_POSE delta layout is SimEnv's own (ulap/sim/robosuite_env.py ACTION)


class RobosuiteBenchmark(Benchmark):
    name = "robosuite"
    action = ACTION

    def __init__(self):
        self._info = {}
        for suite, ids in SUITES.items():
            for i, t in enumerate(ids):
                spec = TASKS[t]
                self._info[t] = TaskInfo("robosuite", t, suite, i, spec.instruction, spec.max_steps)
        missing = set(TASKS) - set(self._info)
        if missing:  # a task added to ulap/sim/robosuite_tasks.py needs a suite here
            raise RuntimeError(f"robosuite benchmark: tasks without a suite: {', '.join(sorted(missing))}")

    def suites(self) -> dict[str, tuple[str, ...]]:
        return dict(SUITES)

    def _tasks(self) -> dict[str, TaskInfo]:
        return self._info

    def _make_env(self, task, camera_size, disturbances, render):
        return RobosuiteEnv(task, camera_size, disturbances=disturbances, render=render)


class RobosuiteEnv(BenchmarkEnv):
    benchmark = "robosuite"
    action = ACTION
    state_dim = STATE_DIM    # eef pos 3 + axis-angle 3 + gripper qpos 2 (SimEnv.observe)

    def __init__(self, task: TaskInfo, camera_size: int = 224, *, disturbances: Disturbances | None = None,
                 render: RenderSettings | None = None, physics: PhysicsSettings | None = None):
        super().__init__(disturbances)
        self.task = task
        physics = physics or PhysicsSettings()
        self.sim = SimEnv(task.id, camera_size, physics=physics, render=render or RenderSettings.fast())
        self.cameras = CameraSpec(CAMERAS[IMAGE], CAMERAS[WRIST_IMAGE], camera_size)
        self.render_settings = self.sim.render_settings
        self.control_hz = float(physics.control_freq)
        self._object: FreeObject | None = None
        self._init_vec: np.ndarray | None = None

    @property
    def spec(self):
        """SimEnv's TaskSpec (what ulap.control.rollout callers read for max_steps/instruction)."""
        return self.sim.spec

    def _reset(self, seed: int, placement: str) -> None:
        self.sim.reset(seed)
        self._init_vec = self.sim.get_state()
        rs = self.sim._env.sim
        self._object = FreeObject(rs.model._model, rs.data._data, self.sim._object_body())

    def _step(self, action: np.ndarray) -> None:
        self.sim.step(action)

    def success(self) -> bool:
        return self.sim.success()

    def observe(self, images: bool = True) -> dict:
        return self.sim.observe(images)

    def render(self, view: str) -> np.ndarray:
        return self.sim.render(self.cameras.name(view))

    def physics(self):
        rs = self.sim._env.sim
        return rs.model._model, rs.data._data

    def get_state(self) -> np.ndarray:
        return self.sim.get_state()

    def sample_initial_state(self, seed: int, placement: str = "id") -> InitialState:
        """The flattened state after reset(seed); computed by resetting this env."""
        self.reset(seed, placement)
        return InitialState(int(seed), placement, self.init_vector())

    def init_vector(self) -> np.ndarray:
        return self._init_vec.copy()

    # ---- disturbance hooks on the task object (SimEnv's object body)
    def object_position(self):
        return self._object.position() if self._object is not None else None

    def set_object_position(self, xyz) -> None:
        self._object.set_position(xyz)

    def set_object_velocity(self, v) -> None:
        self._object.set_velocity(v)

    def object_held(self) -> bool:
        return bool(self.sim.observe(images=False)[PRIVILEGED]["grasped"] > 0.5)

    def object_resting(self) -> bool:
        p = self.sim.observe(images=False)[PRIVILEGED]
        return bool(p["object_pos"][2] < p["table_z"] + p["object_bottom"] + 0.005)

    def close(self) -> None:
        self.sim.close()
