"""ACT (Zhao et al. 2023, "Learning Fine-Grained Bimanual Manipulation with Low-Cost Hardware") as the
learned local branch of the prior-method comparison (paper §4.2, App. B "ACT, SP-VLA, and RT-Cache
comparison"), written after LeRobot's ACT, which the paper uses.

CVAE:
  * VAE encoder (training only): a transformer encoder over [CLS, proprio, a_t .. a_{t+H-1}] (fixed 1-D
    sinusoidal positions, padded target steps masked out of the attention) -> (mu, log sigma^2) of z.
  * policy: a transformer encoder over [z, proprio, task, image feature tokens] (learned 1-D positions for the
    first three, fixed 2-D sinusoidal positions per camera for the image tokens, positions added to queries and
    keys in every layer) and a transformer decoder whose H learned queries cross-attend to it; a linear head
    maps each decoded query to one action. Post-norm layers, ReLU feed-forward, dropout 0.1 (LeRobot's defaults).
  * inference: z fixed to its prior mean, zero (App. B: "the CVAE latent variable z fixed to its prior mean
    of zero rather than sampled"); no temporal ensembling.

Where this differs from the paper's LeRobot ACT, and why:
  * images: LeRobot runs an ImageNet-initialized ResNet18 on both cameras. ImageNet ResNet18 weights cannot
    be fetched here, so ACT reads the frozen EfficientNet-Lite0 feature maps of the `encode` stage (the same
    [V, 192, 7, 7] tokens ULAP reads); the 1x1 input projection takes 192 channels instead of ResNet18's
    512. The backbone is therefore frozen and shared with ULAP, not fine-tuned.
  * task identity (App. B: ACT's inputs include "task identity"): one learned task-embedding token beside the
    latent and proprio tokens (LeRobot has no task input; the paper does not say how it was fed).
`paper_size_parameters` counts the paper's configuration (width 512, LeRobot's layer counts) with a ResNet18
trunk in place of the frozen encoder, to compare with the paper's 51.6M.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn


class ACTError(ValueError):
    """Bad ACT configuration, checkpoint or input (one line)."""


# LeRobot ACTConfig defaults (configuration_act.py): dim_model 512, n_heads 8, dim_feedforward 3200,
# n_encoder_layers 4, n_decoder_layers 1, n_vae_encoder_layers 4, latent_dim 32, dropout 0.1, kl_weight 10,
# chunk_size 100, pre_norm False, ReLU feed-forward.
PAPER_SIZE = {"dim_model": 512, "n_heads": 8, "dim_feedforward": 3200, "n_encoder_layers": 4,
              "n_decoder_layers": 1, "n_vae_encoder_layers": 4}
LEROBOT_CHUNK_SIZE = 100
# CPU default: the same structure at a quarter of the width and half the depth
REDUCED_SIZE = {"dim_model": 128, "n_heads": 4, "dim_feedforward": 512, "n_encoder_layers": 2,
                "n_decoder_layers": 1, "n_vae_encoder_layers": 2}
SIZES = {"paper": PAPER_SIZE, "reduced": REDUCED_SIZE}
PAPER_PARAMETERS = 51.6e6     # §4.2: "ACT's 51.6M-parameter model"
RESNET18_OUT = 512            # channels of ResNet18's layer4


@dataclass(frozen=True)
class ACTConfig:
    chunk: int                    # H: actions predicted per query (the VLA's chunk length)
    action_dim: int
    proprio_dim: int
    num_views: int
    feature_dim: int              # channels of the frozen feature maps (EfficientNet-Lite0: 192)
    grid: int                     # feature map side (7)
    num_tasks: int
    dim_model: int = 512
    n_heads: int = 8
    dim_feedforward: int = 3200
    n_encoder_layers: int = 4
    n_decoder_layers: int = 1
    n_vae_encoder_layers: int = 4
    latent_dim: int = 32
    dropout: float = 0.1
    kl_weight: float = 10.0       # App. B / LeRobot: beta = 10

    def __post_init__(self):
        for name in ("chunk", "action_dim", "proprio_dim", "num_views", "feature_dim", "grid", "num_tasks",
                     "dim_model", "n_heads", "dim_feedforward", "n_encoder_layers", "n_decoder_layers",
                     "n_vae_encoder_layers", "latent_dim"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ACTError(f"ACTConfig.{name}: expected an integer >= 1, got {v!r}")
        if self.dim_model % self.n_heads or self.dim_model % 4:
            raise ACTError(f"ACTConfig.dim_model: expected a multiple of n_heads ({self.n_heads}) and of 4, "
                           f"got {self.dim_model}")
        if not 0 <= self.dropout < 1 or not self.kl_weight >= 0:
            raise ACTError(f"ACTConfig: expected 0 <= dropout < 1 and kl_weight >= 0, got {self.dropout}, "
                           f"{self.kl_weight}")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def sized(cls, size: str, **shape) -> "ACTConfig":
        """A size preset (SIZES) with the data's shape (chunk, widths, views, grid, tasks; kl_weight optional)."""
        if size not in SIZES:
            raise ACTError(f"act.size: expected one of {sorted(SIZES)}, got {size!r}")
        return cls(**shape, **SIZES[size])


def sinusoid_1d(positions: int, dim: int) -> torch.Tensor:
    """[positions, dim] fixed encoding: even channels sin(p / 10000^(2i/d)), odd channels cos."""
    pos = torch.arange(positions, dtype=torch.float64)[:, None]
    i = torch.arange(dim, dtype=torch.float64)[None, :]
    angle = pos / torch.pow(10000.0, 2 * torch.div(i, 2, rounding_mode="floor") / dim)
    out = torch.where(i.long() % 2 == 0, torch.sin(angle), torch.cos(angle))
    return out.float()


def sinusoid_2d(side: int, dim: int) -> torch.Tensor:
    """[side * side, dim] fixed encoding of a square grid (DETR / ACT style): the first half of the
    channels encode the row, the second half the column, each normalized to (0, 2 pi]."""
    half = dim // 2
    coord = torch.arange(1, side + 1, dtype=torch.float64) / (side + 1e-6) * 2 * math.pi
    freq = torch.pow(10000.0, 2 * torch.div(torch.arange(half, dtype=torch.float64), 2, rounding_mode="floor") / half)
    ang = coord[:, None] / freq[None, :]                          # [side, half]
    enc = torch.stack((ang[:, 0::2].sin(), ang[:, 1::2].cos()), dim=-1).flatten(1)   # interleaved sin / cos
    rows = enc[:, None, :].expand(side, side, half)
    cols = enc[None, :, :].expand(side, side, half)
    return torch.cat((rows, cols), dim=-1).reshape(side * side, dim).float()


class EncoderLayer(nn.Module):
    """Post-norm self-attention block; `pos` is added to queries and keys, not to values."""

    def __init__(self, c: ACTConfig):
        super().__init__()
        self.attn = nn.MultiheadAttention(c.dim_model, c.n_heads, dropout=c.dropout)
        self.linear1, self.linear2 = nn.Linear(c.dim_model, c.dim_feedforward), nn.Linear(c.dim_feedforward, c.dim_model)
        self.norm1, self.norm2 = nn.LayerNorm(c.dim_model), nn.LayerNorm(c.dim_model)
        self.drop, self.drop1, self.drop2 = nn.Dropout(c.dropout), nn.Dropout(c.dropout), nn.Dropout(c.dropout)

    def forward(self, x, pos, pad_mask=None):
        qk = x + pos
        x = self.norm1(x + self.drop1(self.attn(qk, qk, x, key_padding_mask=pad_mask, need_weights=False)[0]))
        return self.norm2(x + self.drop2(self.linear2(self.drop(F.relu(self.linear1(x))))))


class DecoderLayer(nn.Module):
    """Post-norm self-attention over the queries, cross-attention to the encoder memory, feed-forward."""

    def __init__(self, c: ACTConfig):
        super().__init__()
        self.self_attn = nn.MultiheadAttention(c.dim_model, c.n_heads, dropout=c.dropout)
        self.cross_attn = nn.MultiheadAttention(c.dim_model, c.n_heads, dropout=c.dropout)
        self.linear1, self.linear2 = nn.Linear(c.dim_model, c.dim_feedforward), nn.Linear(c.dim_feedforward, c.dim_model)
        self.norm1, self.norm2, self.norm3 = (nn.LayerNorm(c.dim_model) for _ in range(3))
        self.drop, self.drop1, self.drop2, self.drop3 = (nn.Dropout(c.dropout) for _ in range(4))

    def forward(self, x, query_pos, memory, memory_pos):
        qk = x + query_pos
        x = self.norm1(x + self.drop1(self.self_attn(qk, qk, x, need_weights=False)[0]))
        x = self.norm2(x + self.drop2(self.cross_attn(x + query_pos, memory + memory_pos, memory,
                                                      need_weights=False)[0]))
        return self.norm3(x + self.drop3(self.linear2(self.drop(F.relu(self.linear1(x))))))


class ACT(nn.Module):
    """forward(features [B, V, C, g, g], proprio [B, Dp], task [B], actions [B, H, Da] or None, pad [B, H] or None)
    -> (standardized chunk [B, H, Da], mu [B, z] or None, log_var [B, z] or None). Inputs are standardized
    (proprio, actions) by the caller. With actions given (training) z is drawn from the VAE posterior;
    without, z = 0 (the prior mean, App. B)."""

    def __init__(self, c: ACTConfig):
        super().__init__()
        self.config = c
        d = c.dim_model
        # VAE encoder
        self.vae_cls = nn.Embedding(1, d)
        self.vae_proprio = nn.Linear(c.proprio_dim, d)
        self.vae_action = nn.Linear(c.action_dim, d)
        self.vae_layers = nn.ModuleList(EncoderLayer(c) for _ in range(c.n_vae_encoder_layers))
        self.vae_out = nn.Linear(d, 2 * c.latent_dim)
        self.register_buffer("vae_pos", sinusoid_1d(2 + c.chunk, d), persistent=False)
        # policy encoder inputs
        self.latent_proj = nn.Linear(c.latent_dim, d)
        self.proprio_proj = nn.Linear(c.proprio_dim, d)
        self.task_embed = nn.Embedding(c.num_tasks, d)
        self.feature_proj = nn.Conv2d(c.feature_dim, d, kernel_size=1)
        self.pos_1d = nn.Embedding(3, d)                       # z, proprio, task
        self.register_buffer("pos_2d", sinusoid_2d(c.grid, d), persistent=False)
        self.encoder_layers = nn.ModuleList(EncoderLayer(c) for _ in range(c.n_encoder_layers))
        # decoder
        self.query_pos = nn.Embedding(c.chunk, d)
        self.decoder_layers = nn.ModuleList(DecoderLayer(c) for _ in range(c.n_decoder_layers))
        self.decoder_norm = nn.LayerNorm(d)
        self.action_head = nn.Linear(d, c.action_dim)
        self._reset()

    def _reset(self):
        """Xavier-uniform on every matrix of the transformers (as LeRobot / DETR)."""
        for mod in (self.vae_layers, self.encoder_layers, self.decoder_layers):
            for p in mod.parameters():
                if p.dim() > 1:
                    nn.init.xavier_uniform_(p)

    def check_inputs(self, features, proprio, task, actions=None) -> None:
        c, b = self.config, features.shape[0]
        if tuple(features.shape[1:]) != (c.num_views, c.feature_dim, c.grid, c.grid):
            raise ACTError(f"features: got {tuple(features.shape)}, expected [B, {c.num_views}, {c.feature_dim}, "
                           f"{c.grid}, {c.grid}]")
        if tuple(proprio.shape) != (b, c.proprio_dim) or tuple(task.shape) != (b,):
            raise ACTError(f"proprio {tuple(proprio.shape)} / task {tuple(task.shape)}: expected [{b}, "
                           f"{c.proprio_dim}] / [{b}]")
        if actions is not None and tuple(actions.shape) != (b, c.chunk, c.action_dim):
            raise ACTError(f"actions: got {tuple(actions.shape)}, expected [{b}, {c.chunk}, {c.action_dim}]")

    def encode_latent(self, proprio, actions, pad=None):
        """(mu, log_var) of the posterior over z from the proprio and the target chunk (VAE encoder)."""
        b = proprio.shape[0]
        tokens = torch.cat([self.vae_cls.weight.expand(b, -1)[:, None], self.vae_proprio(proprio)[:, None],
                            self.vae_action(actions)], dim=1).transpose(0, 1)          # [2 + H, B, d]
        mask = None
        if pad is not None:
            mask = torch.cat([torch.zeros(b, 2, dtype=torch.bool, device=pad.device), pad.bool()], dim=1)
        x = tokens
        pos = self.vae_pos[:, None, :]
        for layer in self.vae_layers:
            x = layer(x, pos, mask)
        stats = self.vae_out(x[0])
        return stats[:, :self.config.latent_dim], stats[:, self.config.latent_dim:]

    def forward(self, features, proprio, task, actions=None, pad=None):
        c = self.config
        self.check_inputs(features, proprio, task, actions)
        b = features.shape[0]
        mu = log_var = None
        if actions is not None:
            mu, log_var = self.encode_latent(proprio, actions, pad)
            z = mu + torch.exp(0.5 * log_var) * torch.randn_like(mu)      # reparameterization
        else:
            z = features.new_zeros(b, c.latent_dim)                         # prior mean (App. B)
        img = self.feature_proj(features.reshape(b * c.num_views, c.feature_dim, c.grid, c.grid))
        img = img.reshape(b, c.num_views, c.dim_model, c.grid * c.grid).permute(1, 3, 0, 2)   # [V, g*g, B, d]
        img = img.reshape(c.num_views * c.grid * c.grid, b, c.dim_model)
        head = torch.stack([self.latent_proj(z), self.proprio_proj(proprio), self.task_embed(task)])  # [3, B, d]
        x = torch.cat([head, img], dim=0)
        pos = torch.cat([self.pos_1d.weight, self.pos_2d.repeat(c.num_views, 1)], dim=0)[:, None, :]
        for layer in self.encoder_layers:
            x = layer(x, pos)
        q = x.new_zeros(c.chunk, b, c.dim_model)
        qpos = self.query_pos.weight[:, None, :]
        for layer in self.decoder_layers:
            q = layer(q, qpos, x, pos)
        out = self.action_head(self.decoder_norm(q)).transpose(0, 1)        # [B, H, Da]
        return out, mu, log_var


def act_loss(pred, target, pad, mu, log_var, kl_weight: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(loss, L1, KL) as LeRobot's ACT: L1 over the non-padded target steps (mean over every element,
    padded ones counted as zero) + kl_weight * KL(q(z | .) || N(0, I)) summed over z, mean over the batch."""
    keep = (~pad.bool()).unsqueeze(-1).to(pred.dtype)
    l1 = (F.l1_loss(pred, target, reduction="none") * keep).mean()
    if mu is None:
        kl = pred.new_zeros(())
    else:
        kl = (-0.5 * (1 + log_var - mu.pow(2) - log_var.exp())).sum(-1).mean()
    return l1 + kl_weight * kl, l1, kl


def parameter_count(model: nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters() if p.requires_grad))


def resnet18_trunk_parameters(frozen_bn: bool = True) -> int:
    """Parameters of ResNet18 up to layer4 (the classifier dropped), as LeRobot's ACT backbone. LeRobot
    swaps BatchNorm for FrozenBatchNorm2d, whose affine terms are buffers: frozen_bn=True counts convolutions only."""
    def conv(cin, cout, k):
        return cin * cout * k * k

    total, bn = conv(3, 64, 7), [64]
    cin = 64
    for cout in (64, 128, 256, 512):
        for block in range(2):
            stride_change = block == 0 and cout != cin
            total += conv(cin if block == 0 else cout, cout, 3) + conv(cout, cout, 3)
            bn += [cout, cout]
            if stride_change:
                total += conv(cin, cout, 1)
                bn.append(cout)
        cin = cout
    return total + (0 if frozen_bn else 2 * sum(bn))


def paper_size_parameters(action_dim: int = 7, proprio_dim: int = 8, num_views: int = 2, num_tasks: int = 10,
                          chunk: int = LEROBOT_CHUNK_SIZE, frozen_bn: bool = True) -> dict:
    """Parameter counts of the paper-size configuration (width 512, LeRobot's layer counts): `ours` as built here
    (frozen 192-channel features in), `lerobot` with LeRobot's image path instead (ResNet18 trunk + a
    512-channel 1x1 projection) and no task token. Defaults: LIBERO's 7-D actions / 8-D state, two cameras,
    LeRobot's chunk_size 100."""
    c = ACTConfig(chunk=chunk, action_dim=action_dim, proprio_dim=proprio_dim, num_views=num_views,
                  feature_dim=192, grid=7, num_tasks=num_tasks, **PAPER_SIZE)
    with torch.device("meta"):
        ours = parameter_count(ACT(c))
    d = c.dim_model
    proj_ours, proj_resnet = 192 * d + d, RESNET18_OUT * d + d
    task = num_tasks * d
    lerobot = ours - proj_ours + proj_resnet - task + resnet18_trunk_parameters(frozen_bn) - d  # one 1-D position fewer
    return {"ours": ours, "lerobot": lerobot, "paper": int(PAPER_PARAMETERS), "resnet18": resnet18_trunk_parameters(frozen_bn)}
