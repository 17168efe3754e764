"""Benchmark-independent, seeded disturbances (paper §4.5: stale chunks meet a changed scene).

Three kinds, each off by default, with magnitudes in SI units so that they mean the same on every
backend whatever its control rate or friction:
- pushes: at `pushes` random control steps the task object is moved `push_distance` m in a random
  horizontal direction, spread over `push_time` s (kinematic: position increments per control step;
  a velocity kick would travel a friction-dependent distance that differs between simulators);
- drift: while it rests untouched, the object creeps at `drift_speed` m/s; its heading does a
  random walk of up to `drift_turn` rad per second;
- actuation noise: Gaussian noise (std `action_noise`, in action units) added to the position and
  rotation deltas of every executed action.
The object is left alone while the gripper holds or touches it, so it can still be grasped.

All draws come from the episode seed (and `salt`) through three independent streams, so the
same (seed, settings) gives the same disturbances in any process, in training rollouts as in
evaluation, and a push that is skipped does not shift the noise of later steps. A backend takes
part through the hooks of ulap.sim.benchmark.BenchmarkEnv (object_position, set_object_position,
object_held, object_resting); `DisturbanceRun.before_step` runs once per control step, before it.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from ulap.sim.robosuite_tasks import Disturbance


@dataclass(frozen=True)
class Disturbances:
    pushes: int = 0                       # pushes per episode
    push_distance: float = 0.04           # m per push
    push_time: float = 0.2                # s over which a push moves the object
    push_window: tuple[int, int] = (10, 120)  # control steps [lo, hi) the push starts are drawn from
    drift_speed: float = 0.0              # m/s while the object rests untouched
    drift_turn: float = 1.0               # rad/s, heading random walk bound
    action_noise: float = 0.0             # std in action units on position/rotation deltas
    salt: int = 0                         # another draw of the same kinds for the same seed

    def __post_init__(self):
        lo, hi = self.push_window
        checks = [
            (isinstance(self.pushes, (int, np.integer)) and not isinstance(self.pushes, bool) and self.pushes >= 0,
             f"pushes must be a non-negative integer, got {self.pushes!r}"),
            (self.push_distance >= 0 and self.push_time > 0, "push_distance must be >= 0 and push_time > 0"),
            (0 <= lo < hi and self.pushes <= hi - lo,
             f"push_window must be 0 <= lo < hi with room for {self.pushes} pushes, got {self.push_window!r}"),
            (self.drift_speed >= 0 and self.drift_turn >= 0, "drift_speed and drift_turn must be >= 0"),
            (self.action_noise >= 0, f"action_noise must be >= 0, got {self.action_noise!r}"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(f"disturbances: {msg}")

    @property
    def enabled(self) -> bool:
        return (self.pushes > 0 and self.push_distance > 0) or self.drift_speed > 0 or self.action_noise > 0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["push_window"] = list(self.push_window)
        return d

    @staticmethod
    def from_dict(d: dict | None) -> Disturbances:
        """From a manifest mapping; unknown keys are a one-line ValueError naming the valid ones."""
        d = dict(d or {})
        valid = set(Disturbances.__dataclass_fields__)
        bad = sorted(set(d) - valid)
        if bad:
            raise ValueError(f"disturbances: unknown setting(s) {', '.join(bad)}; valid: {', '.join(sorted(valid))}")
        if "push_window" in d:
            d["push_window"] = tuple(int(x) for x in d["push_window"])
        return Disturbances(**d)


class DisturbanceRun:
    """The disturbances of one episode: which steps push, the drift heading, the noise stream."""

    def __init__(self, cfg: Disturbances, seed: int, control_dt: float, layout):
        self.cfg, self.dt = cfg, float(control_dt)
        ss = np.random.SeedSequence([int(seed) % 2**63, 0xD157, int(cfg.salt)])
        r_push, self._r_drift, self._r_noise = (np.random.default_rng(s) for s in ss.spawn(3))
        lo, hi = cfg.push_window
        self.push_starts = sorted(int(s) for s in r_push.choice(np.arange(lo, hi), size=cfg.pushes, replace=False))
        self.push_headings = [float(h) for h in r_push.uniform(0, 2 * math.pi, cfg.pushes)]
        self.push_len = max(1, round(cfg.push_time / self.dt))       # control steps per push
        self.heading = float(self._r_drift.uniform(0, 2 * math.pi))
        self.noise_dims = np.asarray(tuple(layout.position) + tuple(layout.rotation), dtype=np.int64)
        self.events: list[dict] = []

    def _push_now(self, step: int) -> float | None:
        for start, heading in zip(self.push_starts, self.push_headings):
            if start <= step < start + self.push_len:
                return heading
        return None

    def before_step(self, env, step: int, action: np.ndarray) -> np.ndarray:
        """Disturb the scene before control step `step` and return the action to execute."""
        cfg = self.cfg
        # every stream draws the same amount each step, whatever happens, so draws stay aligned
        turn = float(self._r_drift.uniform(-1.0, 1.0)) * cfg.drift_turn * self.dt
        noise = self._r_noise.normal(0.0, 1.0, self.noise_dims.size) * cfg.action_noise
        self.heading += turn
        heading = self._push_now(step)
        moving = heading is not None or cfg.drift_speed > 0
        pos = env.object_position() if moving else None
        if pos is not None and not env.object_held():
            delta = np.zeros(3)
            if heading is not None and cfg.push_distance > 0:
                d = cfg.push_distance / self.push_len
                delta[:2] += d * np.array([math.cos(heading), math.sin(heading)])
                if step in self.push_starts:
                    self.events.append({"step": step, "kind": "push", "heading": heading,
                                        "distance": cfg.push_distance})
            if cfg.drift_speed > 0 and env.object_resting():
                delta[:2] += cfg.drift_speed * self.dt * np.array([math.cos(self.heading), math.sin(self.heading)])
            if np.any(delta):
                env.set_object_position(pos + delta)
        elif heading is not None and step in self.push_starts:
            self.events.append({"step": step, "kind": "push_skipped", "heading": heading,
                                "reason": "no free object" if pos is None else "object held"})
        if cfg.action_noise > 0 and self.noise_dims.size:
            action = np.array(action, dtype=np.float64)
            action[self.noise_dims] += noise
        return action


# ---- the dynamic task variant's drift (SimEnv's own, robosuite `lift_moving`) ----------------------
# Disturbance of the dynamic task variant (paper §4.5: stale actions meet a changed scene).
#
# The task object slides over the table at a constant speed; its heading turns by a random angle
# every few control steps and reflects at the border of a square around the table centre. It
# slides only while it rests on the table and no gripper geom touches it, so it can be grasped,
# but a chunk planned from an old observation aims where the object used to be. All randomness
# comes from the episode seed.


class Drift:
    """Per-episode state of a Disturbance acting on one free-joint object of a robosuite env."""

    def __init__(self, cfg: Disturbance, seed: int, env, body_id: int, obj_model):
        self.cfg = cfg
        self._rng = np.random.default_rng([int(seed) % 2**63, 0x5D])
        self.heading = float(self._rng.uniform(0.0, 2.0 * math.pi))
        self._sim = env.sim
        model = env.sim.model
        self._qvel = int(model.get_joint_qvel_addr(obj_model.joints[0])[0])
        self._qpos = int(model.get_joint_qpos_addr(obj_model.joints[0])[0])
        self._obj_geoms = {model.geom_name2id(g) for g in obj_model.contact_geoms}
        grippers = env.robots[0].gripper
        names = [g for gr in (grippers.values() if isinstance(grippers, dict) else [grippers]) for g in gr.contact_geoms]
        self._grip_geoms = {model.geom_name2id(g) for g in names}
        self._centre = np.array(env.table_offset[:2], dtype=np.float64)
        self._rest_z = float(env.table_offset[2] - obj_model.bottom_offset[2])
        self.active = False

    def update(self, step: int) -> None:
        """Once per control step, before its substeps: turn, reflect, decide whether to slide."""
        cfg = self.cfg
        if step % cfg.turn_every == 0:
            self.heading += float(self._rng.uniform(-cfg.max_turn_rad, cfg.max_turn_rad))
        data = self._sim.data
        rel = data.qpos[self._qpos:self._qpos + 2] - self._centre
        vx, vy = math.cos(self.heading), math.sin(self.heading)
        if abs(rel[0]) > cfg.bounds and rel[0] * vx > 0:
            vx = -vx
        if abs(rel[1]) > cfg.bounds and rel[1] * vy > 0:
            vy = -vy
        self.heading = math.atan2(vy, vx)
        on_table = data.qpos[self._qpos + 2] < self._rest_z + 0.005
        self.active = bool(on_table and not self._touched())

    def apply(self) -> None:
        """Every substep: impose the sliding velocity (no spin) while active."""
        if self.active:
            qv = self._sim.data.qvel
            qv[self._qvel] = self.cfg.speed * math.cos(self.heading)
            qv[self._qvel + 1] = self.cfg.speed * math.sin(self.heading)
            qv[self._qvel + 3:self._qvel + 6] = 0.0

    def _touched(self) -> bool:
        data = self._sim.data
        for i in range(data.ncon):
            c = data.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if (g1 in self._obj_geoms and g2 in self._grip_geoms) or (g2 in self._obj_geoms and g1 in self._grip_geoms):
                return True
        return False
