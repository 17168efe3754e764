"""All K ensemble members as one batched computation (paper §3 "Lightweight ensemble"; §4.4 fast path).

`StackedMembers` stacks every member weight on a leading K axis: each Linear becomes one batched matmul
[K, rows, in] @ [K, in, out], attention runs with K folded into the batch, LayerNorm affines are folded
into the Linear that follows them, the last layer computes token 0 only, and each member's
normalization statistics are stacked the same way. Same contract as one `MemberGraph` per member,
stacked: raw features/proprio/history in, raw chunks [K, B, H, Da] and unit-norm embeddings
[K, B, fusion_dim] out. It implements every ULAPConfig switch (state_mlp, history, any grid, widths,
layers, heads, language); `unstackable_reason` names a config it does not implement, and callers then run
the members one by one (ulap/predictor/ensemble.py MembersGraph). Eval mode only (no dropout); the
weights are copied when the module is built.
"""
from __future__ import annotations

import dataclasses
import math

import torch
import torch.nn.functional as F
from torch import nn

# The ULAPConfig fields this module implements. A field added to ULAPConfig later and set away from its
# default makes the config unstackable (the members then run one by one) until it is implemented here.
STACKED_FIELDS = frozenset({"horizon", "action_dim", "proprio_dim", "num_views", "grid", "num_tasks", "feature_dim",
                            "language_dim", "width", "layers", "heads", "ffn", "dropout", "state_mlp", "history"})
STAT_NAMES = ("proprio_mean", "proprio_std", "history_mean", "history_std", "action_mean", "action_std")


class StackingError(ValueError):
    """Members that cannot be stacked (one line)."""


def unstackable_reason(config) -> str | None:
    """Why members of this config cannot run as StackedMembers (None: they can)."""
    for f in dataclasses.fields(config):
        if f.name not in STACKED_FIELDS and getattr(config, f.name) != f.default:
            return f"{type(config).__name__}.{f.name}={getattr(config, f.name)!r} is not implemented by StackedMembers"
    return None


def _folded(norm: nn.LayerNorm, linear: nn.Linear) -> tuple[torch.Tensor, torch.Tensor]:
    """LayerNorm affine folded into the next Linear: linear(norm(x)) = layer_norm(x) @ W + b with
    W = (gamma * linear.weight)^T and b = linear.weight @ beta + linear.bias (exact up to rounding)."""
    return (linear.weight * norm.weight).t(), linear.bias + linear.weight @ norm.bias


def _plain(linear: nn.Linear) -> tuple[torch.Tensor, torch.Tensor]:
    return linear.weight.t(), linear.bias


def _member_tensors(graph, c) -> dict[str, torch.Tensor]:
    """One member's weights and statistics, under the names StackedMembers stacks."""
    m, t = graph.model, graph.model.trunk
    out = {s: getattr(graph, s) for s in STAT_NAMES}

    def put(name, wb):
        out[f"{name}_w"], out[f"{name}_b"] = wb

    put("visual", _folded(t.visual_norm, t.visual_proj))
    put("proprio", _plain(t.proprio_proj))
    if c.history:
        put("action", _plain(t.action_proj))
    out["embed"] = t.pos_embed + t.type_embed[t.type_index]   # the per-token sum Trunk adds
    out["agg_token"], out["task_embed"] = t.agg_token, t.task_embed.weight
    if c.language_dim is not None:
        put("language", _folded(t.language_norm, t.language_proj))
    w, hd = c.width, c.width // c.heads
    for i, blk in enumerate(t.layers):
        qkv_w, qkv_b = _folded(blk.norm1, blk.qkv)
        if i == c.layers - 1:   # last layer: only token 0's output is read (Block first_only)
            def per_head(x):    # [w, w] -> [heads, w, hd]
                return x.reshape(w, c.heads, hd).permute(1, 0, 2)
            out[f"l{i}_q_w"], out[f"l{i}_q_b"] = qkv_w[:, :w], qkv_b[:w]
            out[f"l{i}_key_heads"] = per_head(qkv_w[:, w:2 * w]) * hd ** -0.5
            out[f"l{i}_value_heads"] = per_head(qkv_w[:, 2 * w:])
            out[f"l{i}_v_b"] = qkv_b[2 * w:]
        else:
            out[f"l{i}_qkv_w"], out[f"l{i}_qkv_b"] = qkv_w, qkv_b
        put(f"l{i}_proj", _plain(blk.proj))
        put(f"l{i}_fc1", _folded(blk.norm2, blk.fc1))
        put(f"l{i}_fc2", _plain(blk.fc2))
    put("agg", _folded(t.final_norm, t.agg_proj))
    if c.state_mlp:
        for name in ("fc1", "fc2", "fc3"):
            put(f"state_{name}", _plain(getattr(m.state_mlp, name)))
    out["step_tokens"] = m.head.step_tokens
    put("head_fc1", _folded(m.head.norm, m.head.fc1))
    put("head_fc2", _plain(m.head.fc2))
    return out


class StackedMembers(nn.Module):
    """K MemberGraphs (same config) as one batched module; see the module docstring."""

    def __init__(self, graphs: list):
        super().__init__()
        if not graphs:
            raise StackingError("stacked members: no members")
        c = graphs[0].model.config
        if any(g.model.config != c for g in graphs):
            raise StackingError("stacked members: member configs differ")
        reason = unstackable_reason(c)
        if reason is not None:
            raise StackingError(f"stacked members: {reason}")
        self.config, self.k, self.heads = c, len(graphs), c.heads
        with torch.no_grad():
            per_member = [_member_tensors(g, c) for g in graphs]
        for name in per_member[0]:
            value = torch.stack([p[name].detach().float() for p in per_member])
            if name.endswith("_b") or name == "agg_token":
                value = value.unsqueeze(1)          # [K, 1, out]: broadcasts over the row axis
            elif name in STAT_NAMES:                # proprio [K, 1, Dp]; history / action [K, 1, 1, Da]
                value = value.view(self.k, *([1] * (1 if name.startswith("proprio") else 2)), -1)
            if self.k == 1 and name.endswith(("_w", "_b")):
                value = value[0].view(-1) if name.endswith("_b") else value[0]   # plain 2-D Linear, see _linear
            self.register_buffer(name, value.contiguous(), persistent=False)

    @staticmethod
    def _linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        """[K, rows, in] (or shared [rows, in]) @ [K, in, out] + [K, 1, out]: one batched matmul. With one
        member the weight is a plain [in, out] matrix and the bias [out], so the exported MatMul + Add
        fuses into one Gemm in ONNX Runtime, as the single-member graph does."""
        exporting = torch.onnx.is_in_onnx_export()
        if w.dim() == 2:
            if exporting:
                return torch.matmul(x, w) + b
            return torch.addmm(b, x.reshape(-1, x.shape[-1]), w).view(*x.shape[:-1], w.shape[-1])
        if x.dim() == 3 and not exporting:
            return torch.baddbmm(b, x, w)
        return torch.matmul(x, w) + b

    @staticmethod
    def _norm(x: torch.Tensor, width: int) -> torch.Tensor:
        return F.layer_norm(x, (width,))     # the affine is folded into the next Linear

    def _block(self, x: torch.Tensor, i: int, kb: int, n: int, last: bool) -> torch.Tensor:
        """One pre-LN Block on x [K, B*N, w] (all tokens) -> [K, B*N, w], or [K, B, w] (token 0) if last."""
        k, w = self.k, self.config.width
        hd = w // self.heads
        h = self._norm(x, w)

        def g(name):
            return getattr(self, f"l{i}_{name}")

        if last:
            # Token 0's attention without projecting keys and values of all N tokens: per head j,
            # q0 . (h_n Wk_j + bk_j) = h_n . (Wk_j q0) + const, and the constant cancels in the softmax;
            # sum_n p_n (h_n Wv_j + bv_j) = (sum_n p_n h_n) Wv_j + bv_j since the p_n sum to 1. Same values
            # up to float rounding; the 1/sqrt(hd) scale is in key_heads.
            hh = h.view(k, kb, n, w)
            q = self._linear(hh[:, :, 0], g("q_w"), g("q_b")).view(k, kb, self.heads, hd, 1)
            qk = torch.matmul(g("key_heads").unsqueeze(1), q).squeeze(-1)          # [K, B, heads, w]
            probs = torch.softmax(torch.matmul(qk, hh.transpose(-1, -2)), dim=-1)  # [K, B, heads, N]
            pooled = torch.matmul(probs, hh).unsqueeze(-2)                         # [K, B, heads, 1, w]
            a = torch.matmul(pooled, g("value_heads").unsqueeze(1)).reshape(k, kb, w) + g("v_b")
            x = x.view(k, kb, n, w)[:, :, 0] + self._linear(a, g("proj_w"), g("proj_b"))
        else:
            qkv = self._linear(h, g("qkv_w"), g("qkv_b")).view(k * kb, n, 3, self.heads, hd).permute(2, 0, 3, 1, 4)
            a = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])         # [K*B, heads, N, hd]
            x = x + self._linear(a.transpose(1, 2).reshape(k, kb * n, w), g("proj_w"), g("proj_b"))
        f = F.gelu(self._linear(self._norm(x, w), g("fc1_w"), g("fc1_b")))
        return x + self._linear(f, g("fc2_w"), g("fc2_b"))

    def forward(self, features, proprio, history, task, language=None):
        c, k, w = self.config, self.k, self.config.width
        if features.dim() == 5:   # [B, V, C, g, g] -> [B, V*g*g, C], view-major (ULAP.tokens)
            features = features.flatten(3).transpose(2, 3).flatten(1, 2)
        b, t, _ = features.shape
        p = (proprio.unsqueeze(0) - self.proprio_mean) / self.proprio_std        # [K, B, Dp]
        agg = self.agg_token + self.task_embed[:, task]                           # [K, B, w]
        if language is not None:
            agg = agg + self._linear(self._norm(language, c.language_dim), self.language_w, self.language_b)
        if c.history:
            hist = (history.unsqueeze(0) - self.history_mean) / self.history_std  # [K, B, H, Da]
            action_tokens = [self._linear(hist.reshape(k, b * c.horizon, -1), self.action_w, self.action_b)
                             .view(k, b, c.horizon, w)]
        else:   # no history tokens; history stays an input of exported graphs, adding exactly 0 (Trunk._keep_input)
            agg = agg + history[:, :0].sum(dim=(1, 2)).unsqueeze(-1)
            action_tokens = []
        visual = self._linear(self._norm(features, c.feature_dim).reshape(b * t, -1), self.visual_w, self.visual_b)
        x = torch.cat([agg.unsqueeze(2), self._linear(p, self.proprio_w, self.proprio_b).unsqueeze(2), *action_tokens,
                       visual.view(k, b, t, w)], dim=2)
        n = x.shape[2]
        x = (x + self.embed.unsqueeze(1)).view(k, b * n, w)
        for i in range(c.layers):
            x = self._block(x, i, b, n, last=i == c.layers - 1)
        z_trunk = F.normalize(self._linear(self._norm(x, w), self.agg_w, self.agg_b), dim=-1)   # [K, B, 128]
        if c.state_mlp:
            s = torch.cat([hist.flatten(2), p], dim=2) if c.history else p
            s = F.gelu(self._linear(s, self.state_fc1_w, self.state_fc1_b))
            s = F.gelu(self._linear(s, self.state_fc2_w, self.state_fc2_b))
            z_state = F.normalize(self._linear(s, self.state_fc3_w, self.state_fc3_b), dim=-1)
            fusion = torch.cat([z_trunk, z_state], dim=-1) / math.sqrt(2.0)   # [K, B, 256] (App. B "Fusion")
        else:
            fusion = z_trunk   # App. "Ablation studies": the trunk summary alone (ULAP.forward)
        hz, fd = c.horizon, c.fusion_dim
        x = torch.cat([self.step_tokens.unsqueeze(1).expand(k, b, hz, w),
                       fusion.unsqueeze(2).expand(k, b, hz, fd)], dim=-1).reshape(k, b * hz, w + fd)
        x = F.gelu(self._linear(self._norm(x, w + fd), self.head_fc1_w, self.head_fc1_b))
        actions = self._linear(x, self.head_fc2_w, self.head_fc2_b).view(k, b, hz, -1)
        return actions * self.action_std + self.action_mean, fusion


__all__ = ["STACKED_FIELDS", "StackedMembers", "StackingError", "unstackable_reason"]
