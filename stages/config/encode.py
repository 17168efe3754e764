"""[encode]: the frozen encoder of the `encode` stage (stages/encode.py)."""
from __future__ import annotations

from typing import Literal

from pipeline import DataPath
from stages.config.section import Section


class Encode(Section):
    encoder: str = "efficientnet-lite0"                 # embedded default; paper: theia-tiny
    theia_path: DataPath | None = None                  # local copy of theia-tiny (content enters the key)
    grid: Literal[1, 7, 14] = 7                         # paper App. (token grid): 7x7
    backend: Literal["torch", "onnx"] = "onnx"          # same numbers within 1e-3; ONNX ~4x faster here
