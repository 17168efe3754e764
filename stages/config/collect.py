"""[collect]: the `collect` stage's rollouts or dataset import (stages/collect.py)."""
from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator, model_validator

from pipeline import DataPath
from stages.config.section import Section, known_task


class LeRobotImport(Section):
    """Which features of a LeRobot v3.0 dataset carry our views, state and actions
    (collect.source = "lerobot:PATH"; ulap/io/lerobot.py)."""
    path: DataPath | None = None                        # from collect.source: the dataset's content enters the key
    primary: str = "observation.images.front"           # primary (agent) view: image or video feature [h, w, 3]
    wrist: str = "observation.images.wrist"             # wrist view
    state: str = "observation.state"                    # proprio [8] (ulap/io/observation.py STATE)
    action: str = "action"                              # executed action [7]
    success: str = "next.success"                       # per-frame flag; an episode succeeded if any frame says so
    all_successful: bool = False                        # no success flag: every episode counts as a success
    initial_state: str | None = None                    # feature whose first frame is the flattened sim state (audit)
    task: str | None = None                             # benchmark task of every episode (default: our exported
                                                        # metadata, else the dataset's task text = a task id)

    @field_validator("task")
    @classmethod
    def _task(cls, v):
        return v if v is None else known_task(v)


class Collect(Section):
    policy: str = "teacher"                             # "learned" (the base stage's policy) or remote:ws://host:port
    attempts: int = Field(50, ge=1)                     # train-split attempts per task
    image_format: Literal["jpeg", "png"] = "jpeg"       # frames in the MCAP files
    min_success_rate: float = Field(0.9, ge=0, le=1)    # teacher acceptance per task
    interleaving_states: int = Field(3, ge=0)           # teacher chains: nudged-teacher check states per task (0: off)
    source: str = "simulator"                           # or "lerobot:PATH": import a LeRobot dataset's episodes
    lerobot: LeRobotImport | None = None                # its feature mapping ([collect.lerobot])

    @model_validator(mode="before")
    @classmethod
    def _lerobot_path(cls, data):
        """collect.source = "lerobot:PATH" fills collect.lerobot.path (a DataPath: content-hashed)."""
        if isinstance(data, dict) and isinstance(data.get("source"), str) and data["source"].startswith("lerobot:"):
            path = data["source"].removeprefix("lerobot:")
            table = data.get("lerobot")
            table = dict(table) if isinstance(table, dict) else {} if table is None else table
            if isinstance(table, dict):
                if table.get("path") not in (None, path):
                    raise ValueError(f"collect.lerobot.path: {table['path']!r} differs from collect.source's {path!r}")
                table["path"] = path
            data = dict(data, lerobot=table)
        return data

    @model_validator(mode="after")
    def _source(self):
        if self.source == "simulator":
            if self.lerobot is not None:
                raise ValueError("collect.lerobot: set, but collect.source is 'simulator' (expected "
                                 "collect.source = \"lerobot:PATH\")")
        elif not self.source.startswith("lerobot:") or not self.source.removeprefix("lerobot:"):
            raise ValueError(f"collect.source: expected 'simulator' or 'lerobot:PATH', got {self.source!r}")
        return self
