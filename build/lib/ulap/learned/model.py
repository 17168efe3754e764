"""The learned base's default network: a chunked visuomotor MLP (behaviour cloning with action chunking).

forward(features [B, V, C, g, g], proprio [B, Dp], task [B]) -> standardized chunk [B, H, Da].
Per view, a 1x1 convolution reduces the frozen feature map's C channels to `reduce` and the reduced
map is flattened with its spatial layout kept (where the object is matters, so no pooling); the views,
an MLP embedding of the proprioception and a learned task embedding are concatenated and go through
`layers` residual blocks (LayerNorm, Linear, GELU, dropout) of width `hidden`; a linear head emits all
H x Da actions at once.

Why not the ACT-style transformer (base.architecture = "act" keeps it reachable): measured here on one
core, an ACT of width 256 with 4 encoder layers over the 2 x 49 feature tokens trains at ~10 samples/s;
the ten-minute budget of two cores buys ~12,000 samples, under three epochs of the demonstrations. This
MLP has more parameters than ULAP (and the ACT baseline) yet costs ~10 MFLOP per sample, so the same
minutes buy a hundred epochs.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class ChunkMLPConfig:
    chunk: int
    action_dim: int
    proprio_dim: int
    num_views: int
    feature_dim: int
    grid: int
    num_tasks: int
    reduce: int = 32          # channels per cell after the 1x1 reduction
    hidden: int = 1024
    layers: int = 3
    proprio_width: int = 128
    task_width: int = 64
    dropout: float = 0.1

    def __post_init__(self):
        for name, v in asdict(self).items():
            if name == "dropout":
                if not 0 <= v < 1:
                    raise ValueError(f"ChunkMLPConfig.dropout: expected 0 <= dropout < 1, got {v!r}")
            elif isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"ChunkMLPConfig.{name}: expected an integer >= 1, got {v!r}")

    def to_dict(self) -> dict:
        return asdict(self)


class Block(nn.Module):
    def __init__(self, width: int, dropout: float):
        super().__init__()
        self.norm, self.linear, self.drop = nn.LayerNorm(width), nn.Linear(width, width), nn.Dropout(dropout)

    def forward(self, x):
        return x + self.drop(nn.functional.gelu(self.linear(self.norm(x))))


class ChunkMLP(nn.Module):
    def __init__(self, c: ChunkMLPConfig):
        super().__init__()
        self.config = c
        self.reduce = nn.ModuleList(nn.Conv2d(c.feature_dim, c.reduce, kernel_size=1) for _ in range(c.num_views))
        self.proprio = nn.Sequential(nn.Linear(c.proprio_dim, c.proprio_width), nn.GELU())
        self.task = nn.Embedding(c.num_tasks, c.task_width)
        width_in = c.num_views * c.reduce * c.grid * c.grid + c.proprio_width + c.task_width
        self.inp = nn.Sequential(nn.LayerNorm(width_in), nn.Linear(width_in, c.hidden), nn.GELU(), nn.Dropout(c.dropout))
        self.blocks = nn.Sequential(*(Block(c.hidden, c.dropout) for _ in range(c.layers - 1)))
        self.head = nn.Sequential(nn.LayerNorm(c.hidden), nn.Linear(c.hidden, c.chunk * c.action_dim))

    def check_inputs(self, features, proprio, task) -> None:
        c, b = self.config, features.shape[0]
        if tuple(features.shape[1:]) != (c.num_views, c.feature_dim, c.grid, c.grid):
            raise ValueError(f"features: got {tuple(features.shape)}, expected [B, {c.num_views}, {c.feature_dim}, "
                             f"{c.grid}, {c.grid}]")
        if tuple(proprio.shape) != (b, c.proprio_dim) or tuple(task.shape) != (b,):
            raise ValueError(f"proprio {tuple(proprio.shape)} / task {tuple(task.shape)}: expected [{b}, "
                             f"{c.proprio_dim}] / [{b}]")

    def forward(self, features, proprio, task):
        c = self.config
        self.check_inputs(features, proprio, task)
        views = [torch.relu(conv(features[:, v])).flatten(1) for v, conv in enumerate(self.reduce)]
        x = torch.cat(views + [self.proprio(proprio), self.task(task)], dim=1)
        out = self.head(self.blocks(self.inp(x)))
        return out.reshape(-1, c.chunk, c.action_dim)
