"""MetaWorld 3.1.1 (Sawyer, 50 tasks) behind the benchmark interface (ulap/sim/benchmark.py).

Suites: the difficulty groups of Seo et al. 2022, "Masked World Models for Visual Control" (MWM),
used across MetaWorld papers: easy 28, medium 11, hard 6, very_hard 5 tasks. The lists below are
the ones LeRobot ships (huggingface/lerobot, src/lerobot/envs/metaworld_config.json,
DIFFICULTY_TO_TASKS), which reproduce MWM's grouping with the -v3 task names. MT10 is
MetaWorld's own ten-task set (metaworld.env_dict.MT10_V3), kept as a named subset.

Env: the goal-observable task class (metaworld.env_dict.ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE),
built once per env. `reset(seed)` seeds the class's own reset sampler (`seeded_rand_vec`, the
task's rejection sampling included) from the seed alone, so the same seed gives bit-identical
states and images after any number of earlier episodes. The accepted random vector (object and
goal positions) is the audit vector. Control: 80 Hz (timestep 0.0025 s x frame_skip 5), 4-D
action (xyz mocap delta of 1 cm per unit, gripper +1 closes), 500-step limit as in MetaWorld.

Teacher (ulap/policies/benchmark_teachers.py): MetaWorld's reactive scripted expert
(metaworld.policies.ENV_POLICY_MAP) made a chunked, open-loop one: `snapshot()` saves the full
state (a copy of MjData, which holds the mjSTATE_INTEGRATION state, plus the env's Python-side
episode state), the expert runs H steps forward, `restore()` brings the state back (measured:
196/200 over all 50 tasks at H=16).

Cameras: `corner` (primary) and `gripperPOV` (wrist) at 224x224. `corner` is mounted upside down
in MetaWorld's XML (its up axis points down, xyz_base.xml), so its frames are turned 180°.
Rendering uses the fast settings of ulap/sim/render.py (offsamples 0, buffer = image size, reflection off)
and shadows off (the scene's shadow-casting light costs ~100 ms per frame on llvmpipe here).
"""
from __future__ import annotations

import zlib

import mujoco
import numpy as np
from metaworld.env_dict import ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE
from metaworld.policies import ENV_POLICY_MAP

from ulap.io.observation import IMAGE, PRIVILEGED, PROMPT, STATE, TASK, WRIST_IMAGE
from ulap.sim.benchmark import (
    ActionLayout,
    Benchmark,
    CameraSpec,
    FreeObject,
    InitialState,
    MujocoBenchmarkEnv,
    SceneRenderer,
    TaskInfo,
    free_bodies,
)
from ulap.sim.disturbances import Disturbances
from ulap.sim.render import RenderSettings

# Seo et al. 2022 (MWM) difficulty groups, task lists as in LeRobot's metaworld_config.json
SUITES: dict[str, tuple[str, ...]] = {
    "easy": (
        "button-press-v3", "button-press-topdown-v3", "button-press-topdown-wall-v3", "button-press-wall-v3",
        "coffee-button-v3", "dial-turn-v3", "door-close-v3", "door-lock-v3", "door-open-v3", "door-unlock-v3",
        "drawer-close-v3", "drawer-open-v3", "faucet-close-v3", "faucet-open-v3", "handle-press-v3",
        "handle-press-side-v3", "handle-pull-v3", "handle-pull-side-v3", "lever-pull-v3", "plate-slide-v3",
        "plate-slide-back-v3", "plate-slide-back-side-v3", "plate-slide-side-v3", "reach-v3", "reach-wall-v3",
        "window-close-v3", "window-open-v3", "peg-unplug-side-v3"),
    "medium": (
        "basketball-v3", "bin-picking-v3", "box-close-v3", "coffee-pull-v3", "coffee-push-v3", "hammer-v3",
        "peg-insert-side-v3", "push-wall-v3", "soccer-v3", "sweep-v3", "sweep-into-v3"),
    "hard": ("assembly-v3", "hand-insert-v3", "pick-out-of-hole-v3", "pick-place-v3", "push-v3", "push-back-v3"),
    "very_hard": ("shelf-place-v3", "disassemble-v3", "stick-pull-v3", "stick-push-v3", "pick-place-wall-v3"),
}
DIFFICULTY_SUITES = ("easy", "medium", "hard", "very_hard")
# MetaWorld's MT10 (metaworld.env_dict.MT10_V3), in its order
MT10 = ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3", "drawer-close-v3",
        "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "window-close-v3")

# One-line instructions, paraphrasing the task descriptions of Yu et al. 2019 (MetaWorld, App. A)
INSTRUCTIONS: dict[str, str] = {
    "assembly-v3": "pick up the nut and place it onto the peg",
    "basketball-v3": "dunk the basketball into the basket",
    "bin-picking-v3": "move the puck from one bin into the other bin",
    "box-close-v3": "grasp the lid and close the box with it",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "reach past the wall and press the button from the top",
    "button-press-v3": "press the button",
    "button-press-wall-v3": "reach past the wall and press the button",
    "coffee-button-v3": "push the button on the coffee machine",
    "coffee-pull-v3": "pull the mug out from under the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "rotate the dial half a turn",
    "disassemble-v3": "pick the nut off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "lock the door by turning the lock clockwise",
    "door-open-v3": "open the door",
    "door-unlock-v3": "unlock the door by turning the lock counter-clockwise",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "pull the drawer open",
    "faucet-close-v3": "turn the faucet clockwise to close it",
    "faucet-open-v3": "turn the faucet counter-clockwise to open it",
    "hammer-v3": "hammer the nail into the wall",
    "hand-insert-v3": "insert the gripper into the hole",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up from the side",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "peg-unplug-side-v3": "unplug the peg from the side",
    "pick-out-of-hole-v3": "pick the puck up out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "pick-place-wall-v3": "pick up the puck, go around the wall and place it at the goal",
    "plate-slide-back-side-v3": "slide the plate sideways out of the cabinet",
    "plate-slide-back-v3": "slide the plate back out of the cabinet",
    "plate-slide-side-v3": "slide the plate sideways into the cabinet",
    "plate-slide-v3": "slide the plate into the cabinet",
    "push-back-v3": "push the puck back to the goal",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck around the wall to the goal",
    "reach-v3": "reach the goal position",
    "reach-wall-v3": "reach over the wall to the goal position",
    "shelf-place-v3": "pick up the puck and place it on the shelf",
    "soccer-v3": "kick the ball into the goal",
    "stick-pull-v3": "grasp the stick and pull the box with it",
    "stick-push-v3": "grasp the stick and push the box with it",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-close-v3": "push the window closed",
    "window-open-v3": "push the window open",
}

MAX_STEPS = 500            # MetaWorld's max_path_length
PRIMARY, WRIST = "corner", "gripperPOV"
UPSIDE_DOWN = ("corner",)  # fixed cameras whose up axis points down in xyz_base.xml
_TYPES = (np.ndarray, np.generic, int, float, bool, str, type(None))

ACTION = ActionLayout(dim=4, position=(0, 1, 2), rotation=(), gripper=(3,), low=(-1.0,) * 4, high=(1.0,) * 4,
                      gripper_close=1.0, position_scale_m=0.01)


class MetaWorldBenchmark(Benchmark):
    name = "metaworld"
    action = ACTION

    def __init__(self):
        self._info = {}
        for suite in DIFFICULTY_SUITES:
            for i, t in enumerate(SUITES[suite]):
                self._info[t] = TaskInfo("metaworld", t, suite, i, INSTRUCTIONS[t], MAX_STEPS)

    def suites(self) -> dict[str, tuple[str, ...]]:
        return {**SUITES, "mt10": MT10, "mt50": tuple(t for s in DIFFICULTY_SUITES for t in SUITES[s])}

    def _tasks(self) -> dict[str, TaskInfo]:
        return self._info

    def _make_env(self, task, camera_size, disturbances, render):
        return MetaWorldEnv(task, camera_size, disturbances=disturbances, render=render)


class MetaWorldEnv(MujocoBenchmarkEnv):
    benchmark = "metaworld"
    action = ACTION
    state_dim = 4            # hand xyz + gripper opening (MetaWorld observation[:4])

    def __init__(self, task: TaskInfo, camera_size: int = 224, *, disturbances: Disturbances | None = None,
                 render: RenderSettings | None = None):
        super().__init__(disturbances)
        self.task = task
        self.cameras = CameraSpec(PRIMARY, WRIST, camera_size)
        self.render_settings = render or RenderSettings(hidden=())
        self._env = ALL_V3_ENVIRONMENTS_GOAL_OBSERVABLE[f"{task.id}-goal-observable"](seed=0)
        self._env.max_path_length = 10**9   # the step limit is task.max_steps; lookahead may run past it
        self.model, self.data = self._env.model, self._env.data
        self.control_hz = 1.0 / (self.model.opt.timestep * self._env.frame_skip)
        self._renderer: SceneRenderer | None = None
        self._obs: np.ndarray | None = None
        self._success = False
        self._object: FreeObject | None = None
        self._rest_z = 0.0

    # ---- episode control
    def _reset(self, seed: int, placement: str) -> None:
        env = self._env
        env._freeze_rand_vec = False
        env.seeded_rand_vec = True   # draws from env.np_random, seeded here from the seed alone
        env.np_random = np.random.default_rng([seed % 2**63, zlib.crc32(self.task.id.encode())])
        obs, _ = env.reset()
        # reset_model moves the goal site in the model after the last forward pass: without this the
        # first frame shows the goal marker where the previous episode had it (state is unchanged)
        mujoco.mj_forward(self.model, self.data)
        self._obs, self._success = obs, False
        self._init_vec = np.asarray(env._last_rand_vec, dtype=np.float64).copy()
        self._object = self._main_free_object()
        self._rest_z = float(self._object.position()[2]) if self._object is not None else 0.0

    def _step(self, action: np.ndarray) -> None:
        obs, _, _, _, info = self._env.step(action.astype(np.float32))
        self._obs, self._success = obs, bool(info["success"])

    # ---- state, observations
    def observe(self, images: bool = True) -> dict:
        o = np.asarray(self._obs, dtype=np.float64)
        priv = {"obs": o.copy(), "hand_pos": o[:3].copy(), "gripper": o[3:4].copy(), "object_pos": o[4:7].copy(),
                "goal_pos": o[36:39].copy(), "step": np.array(self.steps)}
        obs = {STATE: o[:4].astype(np.float32), TASK: self.task.id, PROMPT: self.task.instruction, PRIVILEGED: priv}
        if images:
            obs[IMAGE] = self.render(IMAGE)
            obs[WRIST_IMAGE] = self.render(WRIST_IMAGE)
        return obs

    def renderer(self) -> SceneRenderer:
        if self._renderer is None:
            self._renderer = SceneRenderer(self.model, self.cameras.size, self.render_settings,
                                           geomgroups=(1, 1, 1, 0, 0, 0), rotate180=UPSIDE_DOWN)
        return self._renderer

    def render(self, view: str) -> np.ndarray:
        return self.renderer().render(self.data, self.cameras.name(view))

    # ---- initial states
    def sample_initial_state(self, seed: int, placement: str = "id") -> InitialState:
        """The reset's accepted random vector (object/goal positions); computed by a reset of this env."""
        self.reset(seed, placement)
        return InitialState(int(seed), placement, self.init_vector())

    def init_vector(self) -> np.ndarray:
        return self._init_vec.copy()

    def raw_observation(self) -> np.ndarray:
        """MetaWorld's own 39-D observation of the current step (what its scripted experts read)."""
        return self._obs.copy()

    def scripted_expert(self):
        """The task's reactive scripted expert (metaworld.policies.ENV_POLICY_MAP), `get_action(obs39)`."""
        return ENV_POLICY_MAP[self.task.id]()

    # ---- exact save/restore for the chunked teacher
    def snapshot(self) -> tuple:
        """Everything a step changes: all of MjData (a superset of mjSTATE_INTEGRATION, so derived
        quantities come back exactly too) and the env's Python-side episode state."""
        saved = mujoco.MjData(self.model)
        mujoco.mj_copyData(saved, self.model, self.data)
        py = {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in vars(self._env).items()
              if isinstance(v, _TYPES)}
        return saved, py, self._obs.copy(), self._success

    def restore(self, snap: tuple) -> None:
        saved, py, obs, success = snap
        mujoco.mj_copyData(self.data, self.model, saved)  # in place: the env holds this MjData
        for k, v in py.items():
            setattr(self._env, k, v.copy() if isinstance(v, np.ndarray) else v)
        self._obs, self._success = obs.copy(), success

    # ---- disturbance hooks
    def _main_free_object(self) -> FreeObject | None:
        """The free-joint body nearest the observed main object position (None for articulated tasks)."""
        bodies = free_bodies(self.model)
        if not bodies:
            return None
        target = np.asarray(self._obs[4:7])
        dist = [np.linalg.norm(self.data.xpos[b] - target) for b in bodies]
        if min(dist) > 0.05:  # the main object is a door, drawer, button ...: nothing free near it
            return None
        return FreeObject(self.model, self.data, bodies[int(np.argmin(dist))])

    def object_position(self):
        return self._object.position() if self._object is not None else None

    def set_object_position(self, xyz) -> None:
        if self._object is not None:
            self._object.set_position(xyz)

    def set_object_velocity(self, v) -> None:
        if self._object is not None:
            self._object.set_velocity(v)

    def object_held(self) -> bool:
        if self._object is None:
            return False
        pads = {self.model.geom("leftpad_geom").id, self.model.geom("rightpad_geom").id}
        return self._object.touches(pads)

    def object_resting(self) -> bool:
        return self._object is not None and self._object.position()[2] < self._rest_z + 0.005
