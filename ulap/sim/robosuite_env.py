"""SimEnv: one robosuite 1.5 Panda task with fast rendering, LIBERO-style observations and
deterministic resets.

Determinism: the MuJoCo model is built once per env from a fixed per-task scene seed (so the
model XML, and its sha256, are a function of the task only); `reset(seed)` is a soft reset whose
randomness (object placement, robot joint noise, disturbance) comes from `seed` alone. The same
(task, seed, actions) gives bit-identical states and images, in any process and after any number
of earlier episodes in the same env.

Physics (see PhysicsSettings): 20 Hz control as in robosuite; the MuJoCo timestep defaults to
0.005 s (10 substeps per control step) instead of robosuite's 0.002 s, which is ~3x faster
(measured) and keeps the scripted teachers' success above 90 % (measured, see tests/report).
"""
from __future__ import annotations

import functools
import hashlib
import logging
import math
import os
import zlib
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from ulap.io.observation import IMAGE, PRIVILEGED, PROMPT, STATE, TASK, WRIST_IMAGE  # noqa: E402
from ulap.sim.benchmark import ActionLayout  # noqa: E402
from ulap.sim.disturbances import Drift  # noqa: E402
from ulap.sim.render import CameraRenderer, RenderSettings, check_size  # noqa: E402
from ulap.sim.robosuite_tasks import TaskSpec, task_spec  # noqa: E402

CAMERAS = {IMAGE: "agentview", WRIST_IMAGE: "robot0_eye_in_hand"}
# OSC_POSE delta: 7-D, output_max 0.05 m / 0.5 rad per unit (robosuite default controller config)
ACTION = ActionLayout(dim=7, position=(0, 1, 2), rotation=(3, 4, 5), gripper=(6,), low=(-1.0,) * 7,
                      high=(1.0,) * 7, gripper_close=1.0, position_scale_m=0.05)
STATE_DIM = 8   # eef pos 3 + axis-angle 3 + gripper qpos 2 (SimEnv.observe)


@functools.cache
def _robosuite():
    """robosuite and its macros, imported on the first SimEnv: a process that only names tasks or reads
    records (the run's own process) does not load robosuite and its numba kernels (~125 MB)."""
    logging.disable(logging.WARNING)  # robosuite prints macro/robot-model warnings on import
    try:
        import robosuite
        import robosuite.macros as rs_macros
    finally:
        logging.disable(logging.NOTSET)
    logging.getLogger("robosuite_logs").setLevel(logging.ERROR)
    return robosuite, rs_macros


@dataclass(frozen=True)
class PhysicsSettings:
    timestep: float = 0.005   # MuJoCo timestep (robosuite default 0.002)
    control_freq: int = 20    # Hz, robosuite default

    def substeps(self) -> int:
        n = round(1.0 / self.control_freq / self.timestep)
        if n < 1 or abs(n * self.timestep * self.control_freq - 1.0) > 1e-9:
            raise ValueError(f"physics: 1/control_freq must be a multiple of timestep, got "
                             f"timestep={self.timestep}, control_freq={self.control_freq}")
        return n


def quat2axisangle(q_xyzw: np.ndarray) -> np.ndarray:
    """robosuite/LIBERO quat2axisangle (x, y, z, w) -> axis * angle."""
    q = np.asarray(q_xyzw, dtype=np.float64).copy()
    q[3] = min(max(q[3], -1.0), 1.0)
    den = math.sqrt(1.0 - q[3] * q[3])
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return q[:3] * 2.0 * math.acos(q[3]) / den


class SimEnv:
    """A robosuite task behind the project's observation/action conventions. It exposes the parts
    of the benchmark interface (ulap/sim/benchmark.py) that the episode loop and the workers read:
    `benchmark`, `action` (the layout), `state_dim`, `control_hz`, `max_steps`."""

    benchmark = "robosuite"
    action = ACTION
    state_dim = STATE_DIM

    def __init__(self, task: str, camera_size: int = 224, *, physics: PhysicsSettings = PhysicsSettings(),
                 render: RenderSettings = RenderSettings.fast(), scene_seed: int | None = None):
        self.spec: TaskSpec = task_spec(task)
        self.camera_size = check_size(camera_size)
        self.physics = physics
        self.render_settings = render
        self._substeps = physics.substeps()
        self.scene_seed = zlib.crc32(self.spec.id.encode()) if scene_seed is None else int(scene_seed)
        robosuite, rs_macros = _robosuite()
        rs_macros.SIMULATION_TIMESTEP = physics.timestep  # read by robosuite at model/controller build
        saved = np.random.get_state()
        try:
            np.random.seed(self.scene_seed)  # robosuite 1.5 draws from the global numpy RNG
            self._env = robosuite.make(
                self.spec.env_name, robots="Panda", has_renderer=False, has_offscreen_renderer=False,
                use_camera_obs=False, use_object_obs=False, control_freq=physics.control_freq,
                horizon=10**9, ignore_done=True, hard_reset=False, **self.spec.env_kwargs)
        finally:
            np.random.set_state(saved)
        xml = self._env.model.get_xml().replace(os.path.dirname(robosuite.__file__), "ROBOSUITE")
        self.model_sha256 = hashlib.sha256(xml.encode()).hexdigest()
        self._robot = self._env.robots[0]
        self._renderer: CameraRenderer | None = None
        self.seed: int | None = None
        self.steps = 0
        self._hold = 0
        self._drift = None

    @property
    def control_hz(self) -> float:
        return float(self.physics.control_freq)

    @property
    def max_steps(self) -> int:
        return self.spec.max_steps

    # ---- episode control -------------------------------------------------------------
    def reset(self, seed: int) -> dict:
        """Start an episode whose randomness derives from `seed` only; returns obs without images."""
        seed = int(seed)
        _robosuite()[1].SIMULATION_TIMESTEP = self.physics.timestep  # controllers are rebuilt at reset
        saved = np.random.get_state()
        try:
            np.random.seed(seed % 2**32)
            self._env.reset()
        finally:
            np.random.set_state(saved)
        self.seed, self.steps, self._hold = seed, 0, 0
        self._drift = None
        if self.spec.disturbance is not None:
            self._drift = Drift(self.spec.disturbance, seed, self._env, self._object_body(), self._object_model())
        return self.observe(images=False)

    def step(self, action) -> None:
        """One 20 Hz control step with a 7-D OSC_POSE delta action (gripper: +1 closes, -1 opens)."""
        if self.seed is None:
            raise RuntimeError("SimEnv.step: call reset(seed) first")
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            raise ValueError(f"SimEnv.step: expected 7 finite values, got shape {a.shape}")
        a = np.clip(a, -1.0, 1.0)
        env, sim = self._env, self._env.sim
        # robosuite's Base.step without per-substep observables, reward and observation dicts
        if self._drift is not None:
            self._drift.update(self.steps)
        for i in range(self._substeps):
            if self._drift is not None:
                self._drift.apply()
            sim.step1()
            env._pre_action(a, policy_step=(i == 0))
            sim.step2()
        env.timestep += 1
        env.cur_time += env.control_timestep
        self.steps += 1
        self._hold = self._hold + 1 if env._check_success() else 0

    def success(self) -> bool:
        """The task's own check, held for `spec.success_hold` consecutive control steps."""
        return self._hold >= self.spec.success_hold

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._env is not None:
            self._env.close()
            self._env = None

    # ---- state and observations -------------------------------------------------------
    def get_state(self) -> np.ndarray:
        """Flattened MuJoCo state [time, qpos, qvel] (float64)."""
        return np.asarray(self._env.sim.get_state().flatten(), dtype=np.float64)

    def render(self, camera: str) -> np.ndarray:
        """Upright uint8 [s, s, 3] frame of a robosuite camera name."""
        if self._renderer is not None and self._renderer.pid != os.getpid():
            self._renderer = None  # forked child: the parent's GL context is not ours to use or free
        if self._renderer is None:
            self._renderer = CameraRenderer(self._env.sim.model._model, self.camera_size, self.render_settings)
        return self._renderer.render(self._env.sim.data._data, camera)

    def observe(self, images: bool = True) -> dict:
        data = self._env.sim.data
        arm = "right"
        eef_pos = np.array(data.site_xpos[self._robot.eef_site_id[arm]], dtype=np.float64)
        wxyz = np.array(data.get_body_xquat(self._robot.robot_model.eef_name[arm]), dtype=np.float64)
        grip = np.array([data.qpos[i] for i in self._robot._ref_gripper_joint_pos_indexes[arm]])
        state = np.concatenate([eef_pos, quat2axisangle(np.r_[wxyz[1:], wxyz[0]]), grip]).astype(np.float32)
        obs = {STATE: state, TASK: self.spec.id, PROMPT: self.spec.instruction,
               PRIVILEGED: self._privileged(eef_pos, grip)}
        if images:
            for key, cam in CAMERAS.items():
                obs[key] = self.render(cam)
        return obs

    def _object_body(self) -> int:
        env = self._env
        if self.spec.object_body:
            return getattr(env, self.spec.object_body)
        return env.obj_body_id[env.obj_to_use]  # PickPlace*: the object in play

    def _privileged(self, eef_pos: np.ndarray, grip: np.ndarray) -> dict:
        env, data = self._env, self._env.sim.data
        body = self._object_body()
        obj_pos = np.array(data.body_xpos[body])
        site = self._robot.eef_site_id["right"]
        p = {"eef_pos": eef_pos, "eef_xmat": np.array(data.site_xmat[site]).reshape(3, 3),
             "gripper_qpos": grip, "object_pos": obj_pos, "object_quat": np.array(data.body_xquat[body]),
             "object_vel": np.array(env.sim.data.get_body_xvelp(env.sim.model.body_id2name(body))),
             "table_z": np.array(float(env.table_offset[2] if hasattr(env, "table_offset") else env.bin1_pos[2])),
             "step": np.array(self.steps)}
        if hasattr(env, "cubeB_body_id"):
            p["target_pos"] = np.array(data.body_xpos[env.cubeB_body_id])
        elif hasattr(env, "target_bin_placements"):
            p["target_pos"] = np.array(env.target_bin_placements[env.object_id])
        else:
            p["target_pos"] = obj_pos + np.array([0.0, 0.0, 0.1])
        obj = self._object_model()
        p["object_top"] = np.array(float(obj.top_offset[2]))        # centre -> top (m)
        p["object_bottom"] = np.array(float(-obj.bottom_offset[2]))  # centre -> bottom (m)
        p["target_top"] = np.array(float(env.cubeB.top_offset[2]) if hasattr(env, "cubeB") else 0.0)
        p["eef_vel"] = np.array(data.get_site_xvelp(env.sim.model.site_id2name(site)))
        p["grasped"] = np.array(float(env._check_grasp(gripper=self._robot.gripper, object_geoms=obj)))
        return p

    def _object_model(self):
        env = self._env
        obj = getattr(env, "cube", None) or getattr(env, "cubeA", None)
        return obj if obj is not None else env.objects[env.object_id]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
