"""The ULAP predictor: exactly the architecture of the paper's App. B Table "ULAP predictor specification".

Token layout (pinned by the paper's two parameter counts, App. B VLA-JEPA 1,871,815 and
App. B LIBERO-Safety 1,862,151 = trunk 1,421,888 + state MLP 350,848 + head 89,415, Fig. 2):
sequence = [aggregation, proprio, H history actions, V*g*g visual tokens] with
  * one learned position embedding per token   (N = 2 + H + V*g*g rows of 192),
  * one learned type embedding per token group (V + 3 rows: aggregation, proprio, action, each view),
  * a learned aggregation token                 (1 row),
  * a task embedding table                      (num_tasks rows; the "192-D task vector"),
all 192-D. The two counts fix one position row per token (+1 row per extra history step), one
task row per task, and 8 further rows at two views; how those 8 split (here: 2 positions for the
aggregation and proprio tokens, 1 aggregation token, 5 type rows) is our choice: the count is the same.

Ablations (paper App. "Ablation studies"; defaults are the full model, bit for bit):
  * `state_mlp=False`: no state MLP; the head reads the trunk summary alone (see ULAP.forward);
  * `history=False`:   no executed-action history in either branch: no history tokens (N = 2 + V*g*g,
                       V + 2 type rows) and a state MLP on proprioception only (Dp -> 512 -> 512 -> 128);
  * `grid` 1 / 7 / 14: only the visual position rows change, V*g*g of them (App. E.3 "token grid":
                       2, 98 or 392 visual tokens at two views: -18,432 / +56,448 parameters vs 7x7).
"""
from __future__ import annotations

import difflib
import math
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

GRIDS = (1, 7, 14)  # App. E.3: 1x1, 7x7 (default) or the native 14x14 Theia grid


class ModelConfigError(ValueError):
    """A bad ULAP configuration or input shape (one line)."""


@dataclass(frozen=True)
class ULAPConfig:
    horizon: int            # H: actions predicted / history length
    action_dim: int         # D_a
    proprio_dim: int        # D_p
    num_views: int          # cameras
    grid: int               # pooled visual grid per view: 1, 7 or 14
    num_tasks: int          # rows of the task embedding table
    feature_dim: int = 192  # frozen-encoder feature width (Theia-Tiny: 192)
    language_dim: int | None = None  # Cosmos-Policy: 1024 (App. B)
    width: int = 192
    layers: int = 3
    heads: int = 8
    ffn: int = 768
    dropout: float = 0.15
    state_mlp: bool = True  # App. input ablations: False drops the state MLP branch
    history: bool = True    # App. input ablations: False drops the executed-action history from both branches

    def __post_init__(self):
        for name in ("horizon", "action_dim", "proprio_dim", "num_views", "num_tasks", "feature_dim",
                     "width", "layers", "heads", "ffn"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ModelConfigError(f"ULAPConfig.{name}: expected a positive int, got {value!r}")
        if self.grid not in GRIDS:
            raise ModelConfigError(f"ULAPConfig.grid: expected one of {GRIDS}, got {self.grid!r}")
        if self.language_dim is not None and (not isinstance(self.language_dim, int) or self.language_dim < 1):
            raise ModelConfigError(f"ULAPConfig.language_dim: expected None or a positive int, got {self.language_dim!r}")
        if self.width % self.heads:
            raise ModelConfigError(f"ULAPConfig: width {self.width} is not divisible by heads {self.heads}")
        if not 0.0 <= float(self.dropout) < 1.0:
            raise ModelConfigError(f"ULAPConfig.dropout: expected [0, 1), got {self.dropout!r}")
        for name in ("state_mlp", "history"):
            if not isinstance(getattr(self, name), bool):
                raise ModelConfigError(f"ULAPConfig.{name}: expected true or false, got {getattr(self, name)!r}")

    @property
    def visual_tokens(self) -> int:
        return self.num_views * self.grid * self.grid

    @property
    def history_tokens(self) -> int:
        return self.horizon if self.history else 0

    @property
    def num_tokens(self) -> int:
        return 2 + self.history_tokens + self.visual_tokens

    @property
    def fusion_dim(self) -> int:
        """Width of the fusion vector the head reads (and of the risk embedding): 2 x 128, or 128 alone."""
        return 256 if self.state_mlp else 128

    def to_dict(self) -> dict:
        """All fields; the ablation switches only when off, so a full model's member.json is unchanged."""
        out = asdict(self)
        for name in ("state_mlp", "history"):
            if out[name]:
                del out[name]
        return out

    @classmethod
    def from_dict(cls, data: dict, where: str = "config") -> "ULAPConfig":
        known = set(cls.__dataclass_fields__)
        unknown = sorted(set(data) - known)
        if unknown:
            raise ModelConfigError(f"{where}: unknown ULAPConfig fields {unknown}")
        try:
            return cls(**data)
        except TypeError as exc:
            raise ModelConfigError(f"{where}: {exc}") from None


def _dropped(x: torch.Tensor, index: np.ndarray, scale: float) -> torch.Tensor:
    """x * scale with zeros at the flat row-major positions `index`: the same bits as
    (x * scale).masked_fill_(dropped, 0) for the boolean mask with those positions set, in about half the
    time of torch.where here (a vectorized multiply, then a scatter of zeros over the dropped ~15 %)."""
    out = torch.empty(x.shape, dtype=x.dtype)
    torch.mul(x, scale, out=out)
    # numpy has no bfloat16: its bits as int16, where 0 is +0.0 as well
    (out.view(torch.int16) if out.dtype == torch.bfloat16 else out).numpy().reshape(-1)[index] = 0
    return out


class _Drop(torch.autograd.Function):
    """Inverted dropout at the given dropped positions (`index`, flat, int32): x * scale, zero there.
    Only the positions are kept for the backward pass: ~0.6 bytes per activation at p = 0.15, where a
    boolean mask would hold 1 and a float mask 4."""

    @staticmethod
    def forward(ctx, x, index, scale: float):
        ctx.index, ctx.scale = index, scale
        return _dropped(x, index, scale)

    @staticmethod
    def backward(ctx, grad):
        return _dropped(grad, ctx.index, ctx.scale), None, None


class _DropAttend(torch.autograd.Function):
    """drop(p) @ v for attention probabilities p [B, h, n, m] and values v [B, h, m, d], with given
    dropped positions. The backward pass keeps p (softmax's backward keeps it anyway), the positions and
    v, and recomputes the dropped probabilities, instead of keeping them: 41 MB less per layer at batch
    96 with 116 tokens and 8 heads, for ~3 % more time per training step here. The products are the
    batched matrix products that torch.matmul and its autograd compute, in the same layout, so the
    numbers are the same bit for bit (tests/ulap/predictor/test_model.py)."""

    @staticmethod
    def forward(ctx, p, index, scale: float, v):
        b, h, n, m = p.shape
        v3 = v.reshape(b * h, m, v.shape[-1])
        ctx.save_for_backward(p, v3)
        ctx.index, ctx.scale = index, scale
        dropped_p = _dropped(p, index, scale).reshape(b * h, n, m)
        return dropped_p.bmm(v3).view(b, h, n, v.shape[-1])

    @staticmethod
    def backward(ctx, grad):
        p, v3 = ctx.saved_tensors
        b, h, n, m = p.shape
        dropped_p = _dropped(p, ctx.index, ctx.scale).reshape(b * h, n, m)
        g3 = grad.reshape(b * h, n, grad.shape[-1])
        grad_p = g3.bmm(v3.transpose(1, 2)).view(b, h, n, m)
        grad_v = dropped_p.transpose(1, 2).bmm(g3).view(b, h, m, grad.shape[-1])
        return _dropped(grad_p, ctx.index, ctx.scale), None, None, grad_v


def _uint32_bits(rng: np.random.Generator, n: int) -> np.ndarray:
    """The n uint32 values u for which rng.integers(-2**31, 2**31, n, dtype=np.int32) draws u - 2**31:
    for PCG64 the low then the high half of each 64-bit output, read straight from the bit generator
    (~40 % less time than through `integers`); the same stream, so the same masks. Other bit
    generators, an odd n or a half left over from an odd draw go through `integers`."""
    if _raw_pcg64(rng, n):
        return rng.bit_generator.random_raw(n // 2).view(np.uint32)
    return rng.integers(-2 ** 31, 2 ** 31, size=n, dtype=np.int32).view(np.uint32) ^ np.uint32(2 ** 31)


def _raw_pcg64(rng: np.random.Generator, n: int) -> bool:
    bg = rng.bit_generator
    return isinstance(bg, np.random.PCG64) and n % 2 == 0 and not bg.state["has_uint32"]


_MASK_CHUNK = 1 << 17   # 64-bit outputs per draw: a 1 MiB temporary instead of one of 4n bytes


def _dropped_index(rng: np.random.Generator, n: int, k: int) -> np.ndarray:
    """The flat positions, increasing, where _uint32_bits(rng, n) < k (the dropped ones), drawn a chunk
    at a time so that the 4n-byte draw is never held whole: the same stream, so the same mask."""
    dtype = np.int32 if n < 2 ** 31 else np.int64
    if not _raw_pcg64(rng, n):
        return np.flatnonzero(_uint32_bits(rng, n) < np.uint32(k)).astype(dtype)
    bg, threshold, parts = rng.bit_generator, np.uint32(k), []
    for start in range(0, n // 2, _MASK_CHUNK):
        hits = np.flatnonzero(bg.random_raw(min(_MASK_CHUNK, n // 2 - start)).view(np.uint32) < threshold)
        parts.append((hits + 2 * start).astype(dtype))
    return np.concatenate(parts) if parts else np.zeros(0, dtype)


class Dropping(nn.Module):
    """Base for blocks with dropout. With `rng` (a numpy Generator) set, masks come from it: 32-bit
    integers thresholded at p (drop probability round(p*2^32)/2^32), ~2x faster than torch's CPU
    bernoulli here; without it, F.dropout. Either way inverted dropout, off in eval mode."""

    def __init__(self, p: float):
        super().__init__()
        self.p = float(p)
        self.rng: np.random.Generator | None = None

    def _mask(self, shape) -> tuple[np.ndarray, float]:
        """(dropped positions, scale): the flat positions a mask drawn from `rng` drops, and the
        inverted-dropout scale."""
        k = round(self.p * 2 ** 32)
        return _dropped_index(self.rng, math.prod(shape), k), 1.0 / (1.0 - k / 2 ** 32)

    def drop(self, x: torch.Tensor) -> torch.Tensor:
        if not self.training or self.p == 0.0:
            return x
        if self.rng is None or x.device.type != "cpu":
            return F.dropout(x, self.p, True)
        return _Drop.apply(x, *self._mask(x.shape))

    def drop_attend(self, probs: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """drop(probs) @ v, in training with dropout on. With `rng` the dropped copy of the attention
        probabilities is not kept for the backward pass (see _DropAttend)."""
        if self.rng is None or probs.device.type != "cpu":
            return torch.matmul(self.drop(probs), v)
        return _DropAttend.apply(probs, *self._mask(probs.shape), v)


class Block(Dropping):
    """Pre-LayerNorm Transformer layer (same parameters as nn.TransformerEncoderLayer(norm_first=True)),
    written with scaled_dot_product_attention and a fused QKV projection for speed."""

    def __init__(self, width: int, heads: int, ffn: int, dropout: float):
        super().__init__(dropout)
        self.heads = heads
        self.norm1 = nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.norm2 = nn.LayerNorm(width)
        self.fc1 = nn.Linear(width, ffn)
        self.fc2 = nn.Linear(ffn, width)

    def forward(self, x: torch.Tensor, first_only: bool = False) -> torch.Tensor:
        """x [B, N, w] -> [B, N, w]; with first_only, only token 0's output [B, 1, w] is computed (keys and
        values still come from all N tokens): exactly what the last layer needs, since only the
        aggregation token is read out, at ~1/4 of the model's FLOPs less."""
        b, n, w = x.shape
        hd = w // self.heads
        h = self.norm1(x)
        if first_only:
            q = F.linear(h[:, :1], self.qkv.weight[:w], self.qkv.bias[:w]).view(b, 1, self.heads, hd).transpose(1, 2)
            k, v = F.linear(h, self.qkv.weight[w:], self.qkv.bias[w:]).view(b, n, 2, self.heads, hd).permute(2, 0, 3, 1, 4)
            x = x[:, :1]
        else:
            q, k, v = self.qkv(h).view(b, n, 3, self.heads, hd).permute(2, 0, 3, 1, 4)
        if self.training and self.p > 0:  # explicit attention so the probability dropout uses self.drop
            scores = torch.matmul(q * (hd ** -0.5), k.transpose(-1, -2))
            a = self.drop_attend(torch.softmax(scores, dim=-1), v)
        else:
            a = F.scaled_dot_product_attention(q, k, v)
        a = a.transpose(1, 2).reshape(b, x.shape[1], w)
        x = x + self.drop(self.proj(a))
        return x + self.drop(self.fc2(self.drop(F.gelu(self.fc1(self.norm2(x))))))


class Trunk(nn.Module):
    """Input projections, embeddings, 3 pre-LN layers, final LN, aggregation projection (App. B predictor table)."""

    def __init__(self, c: ULAPConfig):
        super().__init__()
        w = c.width
        self.c = c
        self.visual_norm = nn.LayerNorm(c.feature_dim)
        self.visual_proj = nn.Linear(c.feature_dim, w)
        if c.history:
            self.action_proj = nn.Linear(c.action_dim, w)
        self.proprio_proj = nn.Linear(c.proprio_dim, w)
        self.pos_embed = nn.Parameter(torch.zeros(c.num_tokens, w))
        groups = 3 if c.history else 2                                   # agg, proprio[, action]
        self.type_embed = nn.Parameter(torch.zeros(c.num_views + groups, w))  # ..., then one row per view
        self.agg_token = nn.Parameter(torch.zeros(w))
        self.task_embed = nn.Embedding(c.num_tasks, w)
        if c.language_dim is not None:  # App. B: LayerNorm + 1024->192, added to the aggregation token
            self.language_norm = nn.LayerNorm(c.language_dim)
            self.language_proj = nn.Linear(c.language_dim, w)
        self.layers = nn.ModuleList(Block(w, c.heads, c.ffn, c.dropout) for _ in range(c.layers))
        self.final_norm = nn.LayerNorm(w)
        self.agg_proj = nn.Linear(w, 128)
        for p in (self.pos_embed, self.type_embed, self.agg_token, self.task_embed.weight):
            nn.init.trunc_normal_(p, std=0.02)
        # Per-token type index: [agg, proprio, H x action (if history), view 0 tokens, view 1 tokens, ...]
        g2 = c.grid * c.grid
        types = [0, 1] + [2] * c.history_tokens + [groups + v for v in range(c.num_views) for _ in range(g2)]
        self.register_buffer("type_index", torch.tensor(types, dtype=torch.long), persistent=False)

    def forward(self, tokens, proprio, history, task, language=None) -> torch.Tensor:
        agg = self.agg_token + self.task_embed(task)                   # [B, w] task-conditioned
        if not self.c.history:
            agg = agg + self._keep_input(history)
        if language is not None:
            agg = agg + self.language_proj(self.language_norm(language))
        x = torch.cat([
            agg.unsqueeze(1),
            self.proprio_proj(proprio).unsqueeze(1),
            *([self.action_proj(history)] if self.c.history else []),   # history=False: no action tokens
            self.visual_proj(self.visual_norm(tokens)),
        ], dim=1)
        x = x + (self.pos_embed + self.type_embed[self.type_index])
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            x = layer(x, first_only=i == last)  # only the aggregation token is read out (App. B predictor table)
        return F.normalize(self.agg_proj(self.final_norm(x[:, 0])), dim=-1)


    @staticmethod
    def _keep_input(history: torch.Tensor) -> torch.Tensor:
        """history=False: exactly 0 per example ([B, 1]), the sum of an empty slice of `history`. Added to
        the aggregation token so that exported ONNX graphs keep `history` as an input (the local path
        always feeds it; an unused input would be pruned) while it contributes nothing, not even NaN."""
        return history[:, :0].sum(dim=(1, 2)).unsqueeze(-1)


class StateMLP(Dropping):
    """(H*Da + Dp) -> 512 -> 512 -> 128 (Dp -> ... without history); GELU after the first two, dropout after
    the first GELU; l2-norm."""

    def __init__(self, c: ULAPConfig):
        super().__init__(c.dropout)
        self.history = c.history
        self.fc1 = nn.Linear((c.horizon * c.action_dim if c.history else 0) + c.proprio_dim, 512)
        self.fc2 = nn.Linear(512, 512)
        self.fc3 = nn.Linear(512, 128)

    def forward(self, proprio, history) -> torch.Tensor:
        x = torch.cat([history.flatten(1), proprio], dim=1) if self.history else proprio
        x = self.drop(F.gelu(self.fc1(x)))
        return F.normalize(self.fc3(F.gelu(self.fc2(x))), dim=-1)


class ActionHead(Dropping):
    """Each learned 192-D step token ++ 256-D fusion -> LayerNorm(448) -> 192 -> GELU -> dropout -> Da
    (128-D fusion and LayerNorm(320) without the state MLP)."""

    def __init__(self, c: ULAPConfig):
        super().__init__(c.dropout)
        self.step_tokens = nn.Parameter(torch.zeros(c.horizon, c.width))
        nn.init.trunc_normal_(self.step_tokens, std=0.02)
        self.norm = nn.LayerNorm(c.width + c.fusion_dim)
        self.fc1 = nn.Linear(c.width + c.fusion_dim, c.width)
        self.fc2 = nn.Linear(c.width, c.action_dim)

    def forward(self, fusion: torch.Tensor) -> torch.Tensor:
        b, h = fusion.shape[0], self.step_tokens.shape[0]
        x = torch.cat([self.step_tokens.expand(b, h, -1), fusion.unsqueeze(1).expand(b, h, -1)], dim=-1)
        x = self.drop(F.gelu(self.fc1(self.norm(x))))
        return self.fc2(x)


class ULAP(nn.Module):
    """g_theta(I_t, p_t, A^-_t, c) -> next H actions (§3). Inputs and outputs are standardized."""

    def __init__(self, config: ULAPConfig):
        super().__init__()
        self.config = config
        self.trunk = Trunk(config)
        self.state_mlp = StateMLP(config) if config.state_mlp else None
        self.head = ActionHead(config)

    def set_dropout_rng(self, rng: np.random.Generator | None) -> None:
        """Draw dropout masks from `rng` (deterministic, faster on CPU) or from torch's RNG (None)."""
        for module in self.modules():
            if isinstance(module, Dropping):
                module.rng = rng

    def tokens(self, features: torch.Tensor) -> torch.Tensor:
        """[B, V, C, g, g] feature maps (or [B, V*g*g, C] tokens) -> [B, V*g*g, C] tokens, view-major."""
        c = self.config
        if features.dim() == 5:
            if tuple(features.shape[1:]) != (c.num_views, c.feature_dim, c.grid, c.grid):
                raise ModelConfigError(f"features: shape {tuple(features.shape)}, expected "
                                       f"[B, {c.num_views}, {c.feature_dim}, {c.grid}, {c.grid}]")
            return features.flatten(3).transpose(2, 3).flatten(1, 2)
        if features.dim() != 3 or tuple(features.shape[1:]) != (c.visual_tokens, c.feature_dim):
            raise ModelConfigError(f"features: shape {tuple(features.shape)}, expected [B, V, C, g, g] "
                                   f"or tokens [B, {c.visual_tokens}, {c.feature_dim}]")
        return features

    def forward(self, features, proprio, history, task, language=None):
        """Returns (actions [B, H, Da], embedding [B, fusion_dim] with unit l2 norm). `history` is always
        passed ([B, H, Da], so every caller keeps one interface) and ignored when config.history is off."""
        c = self.config
        tokens = self.tokens(features)
        b = tokens.shape[0]
        if tuple(proprio.shape) != (b, c.proprio_dim):
            raise ModelConfigError(f"proprio: shape {tuple(proprio.shape)}, expected [{b}, {c.proprio_dim}]")
        if tuple(history.shape) != (b, c.horizon, c.action_dim):
            raise ModelConfigError(f"history: shape {tuple(history.shape)}, expected [{b}, {c.horizon}, {c.action_dim}]")
        if tuple(task.shape) != (b,):
            raise ModelConfigError(f"task: shape {tuple(task.shape)}, expected [{b}]")
        if (language is None) != (c.language_dim is None):
            raise ModelConfigError(f"language: config language_dim={c.language_dim} but got "
                                   f"{'none' if language is None else tuple(language.shape)}")
        z_trunk = self.trunk(tokens, proprio, history, task, language)
        if self.state_mlp is not None:
            z_state = self.state_mlp(proprio, history)
            fusion = torch.cat([z_trunk, z_state], dim=-1) / math.sqrt(2.0)  # App. B "Fusion"
        else:
            # App. "Ablation studies" (input ablations): "Removing the state MLP retains history and
            # proprioception in the Transformer", so there is one summary left to fuse: the trunk's
            # unit-norm 128-D aggregation output, taken as is (no concatenation, no 1/sqrt(2)); the head's
            # LayerNorm and first layer take 192 + 128 = 320 inputs instead of 448.
            fusion = z_trunk
        return self.head(fusion), fusion


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


def config_parameters(config: ULAPConfig) -> int:
    """Trainable parameters of a ULAP of this config (paper §3: ~1.9 M), counted without allocating weights."""
    with torch.device("meta"):
        return count_parameters(ULAP(config))


def parameter_breakdown(model: ULAP) -> dict[str, int]:
    """Trainable parameters per block: trunk / state_mlp / head (Fig. 2 split) and total (state_mlp 0
    without the state MLP)."""
    out = {name: count_parameters(getattr(model, name)) if getattr(model, name) is not None else 0
           for name in ("trunk", "state_mlp", "head")}
    out["total"] = count_parameters(model)
    return out


@dataclass(frozen=True)
class Preset:
    config: ULAPConfig
    paper_params: int | None  # trainable count stated in the paper, if any
    source: str               # where the setting comes from


def _cfg(h, da, dp, views, tasks, grid=7, language=None) -> ULAPConfig:
    return ULAPConfig(horizon=h, action_dim=da, proprio_dim=dp, num_views=views, grid=grid,
                      num_tasks=tasks, language_dim=language)


# (H, Da, Dp) from App. B "Predictor architecture"; views/tasks from the benchmark subsections.
PRESETS: dict[str, Preset] = {
    "libero-jepa": Preset(_cfg(7, 7, 8, 2, 10), 1_871_815, "App. B VLA-JEPA: 2 views, 10 tasks per suite"),
    "libero-safety": Preset(_cfg(5, 7, 8, 2, 1), 1_862_151, "App. B LIBERO-Safety / Fig. 2: one task"),
    "libero-groot": Preset(_cfg(16, 7, 8, 2, 10), None, "App. B GR00T: 2 views, suite-specific (10 tasks)"),
    "libero-groot-grid1": Preset(_cfg(16, 7, 8, 2, 10, grid=1), None, "App. E.3 token grid 1x1"),
    "libero-groot-grid14": Preset(_cfg(16, 7, 8, 2, 10, grid=14), None, "App. E.3 token grid 14x14"),
    # The paper states 2,118,791 for Cosmos-Policy; this layout gives 2,119,367 (3 x 192 more): the text
    # does not pin which embedding rows that predictor dropped, so the count is reported, not asserted.
    "robocasa-cosmos": Preset(_cfg(16, 7, 9, 3, 24, language=1024), 2_118_791,
                              "App. B Cosmos-Policy: 3 views, 24 tasks, 1024-D language"),
    "libero-smolvla": Preset(_cfg(20, 7, 8, 2, 10), None, "App. F SmolVLA: H=20, 2 views"),
    "so101-real": Preset(_cfg(16, 6, 6, 4, 1), None, "App. B real robot: current+previous ext./wrist views"),
    "embedded-default": Preset(_cfg(16, 7, 8, 2, 3), None, "this repo's robosuite suite; tasks from the manifest"),
}


def preset_config(name: str, num_tasks: int | None = None) -> ULAPConfig:
    """The ULAPConfig of a preset, optionally with the task count replaced (e.g. from the manifest)."""
    if name not in PRESETS:
        close = difflib.get_close_matches(name, PRESETS, n=1, cutoff=0.0)
        raise ModelConfigError(f"unknown ULAP preset {name!r}; closest: {close[0]!r} "
                               f"(known: {', '.join(sorted(PRESETS))})")
    config = PRESETS[name].config
    if num_tasks is not None:
        config = ULAPConfig(**{**config.to_dict(), "num_tasks": num_tasks})
    return config
