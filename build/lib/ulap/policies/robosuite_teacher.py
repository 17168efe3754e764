"""Scripted waypoint teachers on privileged simulator state.

A teacher plays the VLA's role in the embedded benchmark: each call returns a chunk of H
OSC_POSE delta actions planned open loop from the current state (paper §3: chunks execute open
loop). The plan integrates a simple model of the end effector's response to OSC delta commands
(`Plant`), and a per-task stage machine decides targets; the stage is re-inferred from the state
at every call, so a teacher can take over from whatever another policy left behind.
Per-episode randomness (offsets, heights, gains, speeds, dwell times) comes from the episode seed.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from ulap.io.observation import PRIVILEGED
from ulap.policies.base import PolicyMetadata, check_chunk
from ulap.sim.robosuite_tasks import task_spec

# Measured (timestep 0.005 and 0.002, 20 Hz, robosuite default OSC kp 150): an action u moves the
# eef by ~0.25 of the commanded offset (output_max 0.05 m, 0.5 rad) per step at steady state.
POS_STEP = 0.25 * 0.05
ROT_STEP = 0.25 * 0.5
LAG = 0.5              # first-order approach to that steady state, per control step
GRIP_RATE = 0.0039     # finger qpos change per control step (open 0.04, closed 0)
LIFT_TASKS = ("lift", "lift_moving")  # pick up and hold; the others also place
R_DOWN = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])  # site frame, yaw 0


@dataclass
class Plant:
    """Predicted end-effector position, per-step displacement, rotation error and finger opening."""
    pos: np.ndarray
    disp: np.ndarray
    rot_err: np.ndarray
    rot_disp: np.ndarray
    grip: float

    def step(self, u: np.ndarray, g: float) -> None:
        self.disp = self.disp + LAG * (POS_STEP * u[:3] - self.disp)
        self.pos = self.pos + self.disp
        self.rot_disp = self.rot_disp + LAG * (ROT_STEP * u[3:6] - self.rot_disp)
        self.rot_err = self.rot_err - self.rot_disp
        self.grip = float(np.clip(self.grip - GRIP_RATE * g, 0.0, 0.04))


@dataclass(frozen=True)
class Params:
    """Per-episode randomness of a demonstration (drawn from the episode seed)."""
    xy_off: np.ndarray      # grasp offset in the table plane (m)
    grasp_dz: float         # eef site height above the object centre at the grasp (m)
    hover: float            # approach height above the grasp point (m)
    lift: float             # lift / carry clearance (m)
    gain: float             # proportional gain on the predicted error (per step)
    vmax: float             # action magnitude limit for translation
    n_close: int            # steps to hold the gripper closed before moving
    n_release: int          # steps to hold the gripper open before retreating
    yaw_jitter: float       # rad added to the target yaw
    place_off: np.ndarray   # placement offset from the target (pick_place_can: toward the robot)

    @staticmethod
    def draw(rng: np.random.Generator, grasp_dz: tuple[float, float]) -> "Params":
        return Params(xy_off=rng.uniform(-0.004, 0.004, 2), grasp_dz=float(rng.uniform(*grasp_dz)),
                      hover=float(rng.uniform(0.05, 0.09)), lift=float(rng.uniform(0.03, 0.06)),
                      gain=float(rng.uniform(0.3, 0.42)), vmax=float(rng.uniform(0.75, 1.0)),
                      n_close=int(rng.integers(6, 9)), n_release=int(rng.integers(5, 8)),
                      yaw_jitter=float(rng.uniform(-0.15, 0.15)),
                      place_off=np.array([rng.uniform(-0.04, 0.0), rng.uniform(-0.055, -0.01)]))


def _yaw(quat_wxyz: np.ndarray) -> float:
    w, x, y, z = quat_wxyz
    return float(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


class Teacher:
    """Waypoint expert for lift / lift_moving, stack and pick_place_can (task chosen at reset)."""

    def __init__(self, chunk_length: int = 16, name: str = "teacher"):
        if isinstance(chunk_length, bool) or not isinstance(chunk_length, (int, np.integer)) or chunk_length < 1:
            raise ValueError(f"teacher: chunk_length must be a positive integer, got {chunk_length!r}")
        self.metadata = PolicyMetadata(name=name, chunk_length=int(chunk_length), needs_images=False)
        self.task: str | None = None
        self.params: Params | None = None

    def reset(self, task: str, seed: int) -> None:
        self.task = task_spec(task).id
        if self.task not in LIFT_TASKS + ("stack", "pick_place_can"):
            raise ValueError(f"teacher: no scripted expert for task {self.task!r}")
        rng = np.random.default_rng([int(seed) % 2**63, zlib.crc32(self.task.encode())])
        can = self.task == "pick_place_can"
        self.params = Params.draw(rng, (0.005, 0.02) if can else (-0.004, 0.004))

    # ---- planning ----------------------------------------------------------------------
    def act(self, observation: dict) -> np.ndarray:
        if self.params is None:
            raise RuntimeError("teacher: call reset(task, seed) before act")
        p = observation[PRIVILEGED]
        w = {k: np.asarray(v, dtype=np.float64) for k, v in p.items()}
        plant = Plant(pos=w["eef_pos"].copy(), disp=w["eef_vel"] * 0.05, rot_err=self._rot_err(w),
                      rot_disp=np.zeros(3), grip=float(np.mean(np.abs(w["gripper_qpos"]))))
        grasped = bool(w["grasped"] > 0.5)
        carry_off = (w["object_pos"] - w["eef_pos"]) if grasped else np.array([0, 0, -self.params.grasp_dz])
        stage, count = self._infer(w, plant, grasped)
        out = np.zeros((self.metadata.chunk_length, 7), dtype=np.float64)
        for j in range(self.metadata.chunk_length):
            target, g, stage, count = self._stage_step(stage, count, plant, w, carry_off)
            err = target - plant.pos - plant.disp  # damp with the displacement already under way
            u = np.clip(self.params.gain * err / POS_STEP, -self.params.vmax, self.params.vmax)
            ur = np.clip(0.25 * plant.rot_err / ROT_STEP, -0.6, 0.6)  # slow turns: less position drift
            out[j, :3], out[j, 3:6], out[j, 6] = u, ur, g
            plant.step(out[j], g)
        # check_chunk's np.clip with tuple bounds upcasts to float64 under numpy 2: cast back
        return check_chunk(out, self.metadata, f"teacher[{self.task}]").astype(np.float32)

    def _rot_err(self, w: dict) -> np.ndarray:
        """Axis-angle (world) rotating the current gripper frame to the target (down, aligned yaw)."""
        yaw = self.params.yaw_jitter
        if self.task != "pick_place_can":  # align the fingers with a cube face (cube yaw mod 90°)
            cube = _yaw(w["object_quat"])
            yaw += (cube + np.pi / 4) % (np.pi / 2) - np.pi / 4
        target = Rotation.from_euler("z", yaw).as_matrix() @ R_DOWN
        return Rotation.from_matrix(target @ w["eef_xmat"].T).as_rotvec()

    def _grasp_point(self, w: dict) -> np.ndarray:
        o = w["object_pos"]
        return np.array([o[0] + self.params.xy_off[0], o[1] + self.params.xy_off[1], o[2] + self.params.grasp_dz])

    def _place_obj_z(self, w: dict, clearance: float) -> float:
        """Height of the object centre when it hovers `clearance` above its placement surface."""
        if self.task == "stack":
            return float(w["target_pos"][2] + w["target_top"] + w["object_bottom"] + clearance)
        return float(w["target_pos"][2] + w["object_bottom"] + clearance)  # bin floor

    def _place_xy(self, w: dict) -> np.ndarray:
        """Where the object goes: on the green cube, or in the target bin quadrant (nearer the robot)."""
        xy = w["target_pos"][:2].copy()
        return xy + self.params.place_off if self.task == "pick_place_can" else xy

    def _release_clearance(self) -> float:
        """Object clearance above its placement surface when the gripper opens."""
        return 0.004 if self.task == "stack" else 0.03

    def _carry_clearance(self) -> float:
        """Object clearance above its placement surface while carrying (the bins have walls)."""
        return self.params.lift + (0.1 if self.task == "pick_place_can" else 0.0)  # bin walls 0.1 m

    def _infer(self, w: dict, plant: Plant, grasped: bool) -> tuple[str, int]:
        """Stage from the current state (robust to where another policy left the robot)."""
        obj, eef, prm = w["object_pos"], w["eef_pos"], self.params
        gp = self._grasp_point(w)
        xy_err = np.linalg.norm(eef[:2] - gp[:2])
        if grasped and plant.grip > 0.005:
            if self.task in LIFT_TASKS:
                return "lift", 0
            near = 0.05 if self.task == "pick_place_can" else 0.02
            if np.linalg.norm(obj[:2] - self._place_xy(w)) < near:
                if obj[2] > self._place_obj_z(w, self._release_clearance() + 0.008):  # above it: go down
                    return "lower", 0
                return "release", prm.n_release  # resting on the placement: let go
            return "lift", 0
        if self.task not in LIFT_TASKS and self._placed(w):
            return "retreat", 0
        near = xy_err < 0.012 and abs(eef[2] - gp[2]) < 0.012
        if near and 0.008 < plant.grip < 0.038:  # closing around the object: keep closing
            return "close", max(2, int(np.ceil((plant.grip - 0.015) / GRIP_RATE)) + 3)
        if plant.grip <= 0.008 and eef[2] < gp[2] + prm.hover:  # closed on nothing: reopen, rise
            return "approach", 0
        if xy_err < 0.012 and eef[2] < gp[2] + prm.hover + 0.02:
            return "descend", 0
        return "approach", 0

    def _placed(self, w: dict) -> bool:
        obj, tgt = w["object_pos"], w["target_pos"]
        if self.task == "stack":
            return np.linalg.norm(obj[:2] - tgt[:2]) < 0.02 and obj[2] > tgt[2] + w["target_top"]
        d = np.abs(obj[:2] - tgt[:2])  # inside the target quadrant (robosuite: 0.195 x 0.245 m)
        return bool(d[0] < 0.09 and d[1] < 0.11 and obj[2] < tgt[2] + 0.1)

    def _stage_step(self, stage: str, count: int, plant: Plant, w: dict, carry_off: np.ndarray):
        """(target eef position, gripper command, next stage, next counter) for one planned step."""
        prm, gp = self.params, self._grasp_point(w)
        if stage == "approach":
            t = gp + np.array([0, 0, prm.hover])
            if plant.grip > 0.03 and np.linalg.norm(plant.pos[:2] - t[:2]) < 0.01 and abs(plant.pos[2] - t[2]) < 0.03:
                stage = "descend"
            return t, -1.0, stage, 0
        if stage == "descend":  # descend only while aligned and open
            t = gp.copy()
            if plant.grip < 0.03 or np.linalg.norm(plant.pos[:2] - gp[:2]) > 0.01:
                t[2] = max(t[2], plant.pos[2])
            if np.linalg.norm(plant.pos - gp) < 0.007 and np.linalg.norm(plant.disp) < 0.004:
                return t, 1.0, "close", prm.n_close
            return t, -1.0, stage, 0
        if stage == "close":
            return gp, 1.0, ("lift" if count <= 1 else "close"), count - 1
        if stage == "lift":
            if self.task in LIFT_TASKS:
                return np.array([gp[0], gp[1], gp[2] + 0.12 + prm.lift]), 1.0, stage, 0
            z = self._place_obj_z(w, self._carry_clearance()) - carry_off[2]
            here = plant.pos
            t = np.array([here[0], here[1], z])
            if abs(here[2] - z) < 0.02:
                stage = "carry"
            return t, 1.0, stage, 0
        if stage == "carry":
            z = self._place_obj_z(w, self._carry_clearance()) - carry_off[2]
            xy = self._place_xy(w) - carry_off[:2]
            t = np.array([xy[0], xy[1], z])
            if np.linalg.norm(plant.pos[:2] - t[:2]) < 0.008:
                stage = "lower"
            return t, 1.0, stage, 0
        if stage == "lower":  # descend only while aligned (the xy correction continues throughout)
            xy = self._place_xy(w) - carry_off[:2]
            t = np.array([xy[0], xy[1], self._place_obj_z(w, self._release_clearance()) - carry_off[2]])
            if np.linalg.norm(plant.pos[:2] - t[:2]) > (0.01 if self.task == "stack" else 0.025):
                t[2] = max(t[2], plant.pos[2])
            if np.linalg.norm(plant.pos - t) < 0.006:
                return t, -1.0, "release", prm.n_release
            return t, 1.0, stage, 0
        if stage == "release":
            return plant.pos - plant.disp, -1.0, ("retreat" if count <= 1 else "release"), count - 1
        if stage == "retreat":
            base = self._place_obj_z(w, 0.0) - carry_off[2]
            return np.array([plant.pos[0], plant.pos[1], base + 0.12]), -1.0, stage, 0
        raise AssertionError(stage)
