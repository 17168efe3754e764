"""Registry of the embedded benchmark's robosuite 1.5 Panda tasks.

Each task has an id, a one-line language instruction, an episode step limit, the robosuite
environment it wraps and, for the dynamic variant used by the latency experiment (paper §4.5),
a disturbance that moves the target object during the episode.
"""
from __future__ import annotations

import difflib
from dataclasses import dataclass, field


@dataclass(frozen=True)
class Disturbance:
    """The dynamic variant's object drift (see ulap/sim/disturbances.py): the object slides at
    `speed` m/s while it rests on the table untouched by the gripper; its heading turns by up to
    `max_turn_rad` every `turn_every` control steps and reflects `bounds` m from the table centre."""
    speed: float = 0.05
    turn_every: int = 10
    max_turn_rad: float = 1.0
    bounds: float = 0.10


@dataclass(frozen=True)
class TaskSpec:
    id: str
    instruction: str
    max_steps: int
    env_name: str                        # robosuite environment name
    env_kwargs: dict = field(default_factory=dict)
    object_body: str = ""                # robosuite attribute holding the main object's body id
    disturbance: Disturbance | None = None
    success_hold: int = 3                # consecutive control steps the task check must hold


TASKS: dict[str, TaskSpec] = {
    t.id: t for t in (
        TaskSpec("lift", "pick up the red cube", 120, "Lift", object_body="cube_body_id"),
        TaskSpec("stack", "stack the red cube on the green cube", 220, "Stack",
                 object_body="cubeA_body_id"),
        TaskSpec("pick_place_can", "put the can into the bottom-right bin", 320, "PickPlaceCan"),
        # dynamic variant for the latency experiment (§4.5): meant for exec horizons <= 8 (the paper
        # executes 5 of 10); the teacher alone, measured: 30/30 at H=16/exec 8, ~50 % when all 16
        # actions of a chunk run open loop, and under manifests/latency.toml (10 generated, 5 executed)
        # 120/120 without delay but 33/100 with the paper's 3-step delay
        TaskSpec("lift_moving", "pick up the sliding red cube", 160, "Lift",
                 object_body="cube_body_id", disturbance=Disturbance()),
    )
}


def task_ids() -> list[str]:
    return sorted(TASKS)


def task_spec(task: str) -> TaskSpec:
    """The task's spec; an unknown id gives a one-line ValueError with the closest match."""
    if task in TASKS:
        return TASKS[task]
    close = difflib.get_close_matches(str(task), TASKS, n=1)
    hint = f" (did you mean {close[0]!r}?)" if close else ""
    raise ValueError(f"unknown task {task!r}{hint}; valid tasks: {', '.join(task_ids())}")
