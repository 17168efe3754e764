"""Training throughput of one ULAP member against this CPU's matrix-multiply rate, in one run.

One training step (batch 96, the default robosuite shapes: 2 views of 7x7x320 EfficientNet-Lite0
features, H = 16, 7-D actions, 8-D proprio) at one torch thread, as each member trains in `train`:
- samples/s of the step as `ulap.training.trainer` runs it (forward, Smooth-L1, backward, AdamW, inside
  `ulap.training.heap.steady_heap`), split into forward / backward / optimizer, beside the previous
  implementation (the step as it was before the speed work: float dropout masks kept for the backward
  pass, the dropped attention probabilities kept too, masks drawn through `Generator.integers`, on
  glibc's default heap, which re-faults the large blocks every step; the same mask stream, so the
  same numbers) and the same step without dropout (what the seeded dropout masks cost now);
- the model's FLOPs per sample (counted from its matrix products) and the fraction of the float32
  GEMM rate measured here on the model's own shapes (the CPU's practical peak);
- bf16 GEMM beside float32 on the same shapes, and the step under bf16 autocast (`train.cpu_bf16`):
  faster only on a CPU with native bf16 (AVX-512 BF16, AMX), far slower without;
- the time the step spends inside its GEMMs, measured in the step (profiler), against the step time
  that 2x the previous implementation's rate allows: above 1, the GEMMs alone take longer than that.

The variants run in alternating blocks of steps (previous, current, without dropout, then the GEMM
rates; `--rounds` times), and each figure is the median over its blocks' steps: this machine's speed
drifts by +-15 % within minutes, and a variant timed alone would carry the drift into the ratio.

    .venv/bin/python bench/bench_train.py [--rounds 4] [--steps 3] [--out results.json]
"""
from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from ulap.predictor.model import ULAP, Dropping, ULAPConfig  # noqa: E402
from ulap.training.heap import steady_heap  # noqa: E402
from ulap.training.trainer import masked_smooth_l1  # noqa: E402

B = 96


def config(dropout: float = 0.15) -> ULAPConfig:
    return ULAPConfig(horizon=16, action_dim=7, proprio_dim=8, num_views=2, grid=7, num_tasks=4, feature_dim=320,
                      dropout=dropout)


def batch(seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(B, 2, 320, 7, 7, generator=g), torch.randn(B, 8, generator=g), torch.randn(B, 16, 7, generator=g),
            torch.zeros(B, dtype=torch.long), torch.randn(B, 16, 7, generator=g), torch.ones(B, 16))


class _MaskMul(torch.autograd.Function):
    """The previous dropout: x times a float mask (0 or the inverted-dropout scale), the mask kept."""

    @staticmethod
    def forward(ctx, x, mask):
        ctx.save_for_backward(mask)
        return x * mask

    @staticmethod
    def backward(ctx, grad):
        (mask,) = ctx.saved_tensors
        return grad * mask, None


def _previous_drop(self: Dropping, x: torch.Tensor) -> torch.Tensor:
    if not self.training or self.p == 0.0:
        return x
    k = round(self.p * 2 ** 32)
    bits = torch.from_numpy(self.rng.integers(-2 ** 31, 2 ** 31, size=tuple(x.shape), dtype=np.int32))
    return _MaskMul.apply(x, torch.where(bits >= k - 2 ** 31, 1.0 / (1.0 - k / 2 ** 32), 0.0))


@contextlib.contextmanager
def previous_implementation():
    """Dropping's methods as they were before the speed work, and glibc's default heap."""
    saved = Dropping.drop, Dropping.drop_attend
    Dropping.drop = _previous_drop
    Dropping.drop_attend = lambda self, probs, v: torch.matmul(self.drop(probs), v)
    try:
        yield
    finally:
        Dropping.drop, Dropping.drop_attend = saved


class _Steps:
    """One variant's model, optimizer and batch, trained a block of steps at a time; the seconds of each
    step's forward, backward and optimizer parts are collected across blocks."""

    def __init__(self, c: ULAPConfig, previous: bool = False, bf16: bool = False):
        torch.manual_seed(0)
        self.model = ULAP(c)
        self.model.set_dropout_rng(np.random.Generator(np.random.PCG64([0, 1])))
        self.model.train()
        self.opt = torch.optim.AdamW(self.model.parameters(), lr=6e-4, weight_decay=0.05)
        self.data = batch()
        self.previous, self.bf16, self.parts, self.steps, self.loss = previous, bf16, [], 0, float("nan")

    def block(self, steps: int) -> None:
        """One warm-up step (a block's first step pays for the heap it enters), then `steps` timed."""
        with previous_implementation() if self.previous else steady_heap():
            for i in range(steps + 1):
                self.step(timed=i > 0)

    def step(self, timed: bool) -> None:
        feats, prop, hist, task, target, mask = self.data
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=self.bf16):   # train.cpu_bf16
            pred, _ = self.model(feats, prop, hist, task)
        loss = masked_smooth_l1(pred.float(), target, mask, 1.0)
        t1 = time.perf_counter()
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        t2 = time.perf_counter()
        self.opt.step()
        t3 = time.perf_counter()
        self.steps, self.loss = self.steps + 1, float(loss)
        if timed:
            self.parts.append((t1 - t0, t2 - t1, t3 - t2))

    def summary(self) -> dict:
        fwd, bwd, optim = (float(np.median([p[k] for p in self.parts])) for k in range(3))
        total = fwd + bwd + optim
        return {"samples_per_s": round(B / total, 1), "step_ms": round(total * 1e3, 1), "last_loss": self.loss,
                "steps": self.steps, "forward_ms": round(fwd * 1e3, 1), "backward_ms": round(bwd * 1e3, 1),
                "optimizer_ms": round(optim * 1e3, 1)}


def interleaved(variants: dict[str, tuple], rounds: int, steps: int, between=None) -> dict:
    """The variants' steps in alternating blocks (`rounds` blocks of `steps` each), so that a machine
    whose speed drifts during the run slows them alike; per-step medians over all blocks. `between`
    runs after each round (the GEMM rates are measured there)."""
    runners = {name: _Steps(*v) for name, v in variants.items()}
    for r in range(rounds):
        for name, runner in runners.items():
            runner.block(steps)
            print(f"[bench_train] round {r + 1}/{rounds}: {name} done", file=sys.stderr, flush=True)
        if between is not None:
            between()
    return {name: runner.summary() for name, runner in runners.items()}


GEMM_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm")


def gemm_time_in_step(c: ULAPConfig, steps: int = 2) -> dict:
    """The seconds the current step spends inside its matrix products, measured in the step itself
    (torch's profiler, the self time of the GEMM ops), beside the profiled step's wall time: unlike the
    isolated GEMM rates, this carries the step's own cache state and transposed operands."""
    from torch.profiler import ProfilerActivity, profile

    runner = _Steps(c)
    with steady_heap():
        runner.step(timed=False)   # warm-up
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            t0 = time.perf_counter()
            for _ in range(steps):
                runner.step(timed=False)
            wall = (time.perf_counter() - t0) / steps
    gemm = sum(e.self_cpu_time_total for e in prof.key_averages() if e.key in GEMM_OPS) / 1e6 / steps
    return {"gemm_ms": round(gemm * 1e3, 1), "profiled_step_ms": round(wall * 1e3, 1),
            "gemm_share": round(gemm / wall, 3)}


def count_flops(c: ULAPConfig) -> float:
    """Forward FLOPs per sample from the matrix products (linear layers and attention), via the
    profiler's FLOP counter on one eval-mode pass."""
    from torch.utils.flop_counter import FlopCounterMode

    model = ULAP(c).eval()
    feats, prop, hist, task, _, _ = batch()
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        model(feats, prop, hist, task)
    return counter.get_total_flops() / B


def gemm_rate(m: int, k: int, n: int, dtype=torch.float32, reps: int = 10) -> float:
    a, b = torch.randn(m, k).to(dtype), torch.randn(k, n).to(dtype)
    for _ in range(2):
        a @ b
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ b
    return 2 * m * k * n * reps / (time.perf_counter() - t0) / 1e9


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3, help="timed training steps per block")
    ap.add_argument("--rounds", type=int, default=4, help="blocks per variant, interleaved")
    ap.add_argument("--out", type=Path, default=None, help="write the results JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    tokens = B * (2 * 49 + 16 + 2)   # visual + action-history + proprio/aggregation tokens of a batch
    shapes = {"qkv": (tokens, 192, 576), "ffn_in": (tokens, 192, 768), "ffn_out": (tokens, 768, 192),
              "visual_proj": (B * 98, 320, 192)}
    rates = {name: [] for name in shapes}

    def measure_gemms():
        for name, s in shapes.items():
            rates[name].append(gemm_rate(*s))

    # the previous implementation first in each round: glibc's thresholds as a fresh worker has them
    steps = interleaved({"previous": (config(), True), "current": (config(), False),
                         "without_dropout": (config(dropout=0.0), False), "cpu_bf16": (config(), False, True)},
                        args.rounds, args.steps, measure_gemms)
    previous, train, no_dropout, bf16_step = (steps[k] for k in ("previous", "current", "without_dropout", "cpu_bf16"))
    fp32 = {name: round(float(np.median(r)), 1) for name, r in rates.items()}
    bf16 = {name: round(gemm_rate(*s, dtype=torch.bfloat16, reps=2), 1) for name, s in shapes.items()}
    peak = max(fp32.values())
    fwd_flops = count_flops(config())
    in_step = gemm_time_in_step(config())
    two_x_ms = 1e3 * B / (2 * previous["samples_per_s"])   # the step time 2x the previous rate allows
    step_flops = 3 * fwd_flops   # backward ~ 2x forward (input and weight gradients)
    achieved = train["samples_per_s"] * step_flops / 1e9
    result = {
        "threads": 1, "batch": B, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "rounds": args.rounds, "steps_per_round": args.steps,
        "gemm_gflops_fp32": fp32, "gemm_gflops_bf16": bf16,
        "bf16_over_fp32": round(float(np.mean([bf16[k] / fp32[k] for k in fp32])), 3),
        "forward_mflop_per_sample": round(fwd_flops / 1e6, 1),
        "train_step": train, "train_step_previous": previous,
        "speedup_over_previous": round(train["samples_per_s"] / previous["samples_per_s"], 2),
        "same_loss_as_previous": train["last_loss"] == previous["last_loss"],   # same masks, same numbers
        "train_step_without_dropout": no_dropout,
        "train_step_cpu_bf16": bf16_step,
        "cpu_bf16_speedup_over_previous": round(bf16_step["samples_per_s"] / previous["samples_per_s"], 2),
        "achieved_gflops": round(achieved, 1), "fraction_of_gemm_peak": round(achieved / peak, 3),
        "gemm_bound_samples_per_s": round(peak * 1e9 / step_flops, 1),
        "dropout_share_of_step": round(1 - no_dropout["step_ms"] / train["step_ms"], 3),
        "gemm_in_step": in_step,
        "step_ms_at_2x_previous": round(two_x_ms, 1),
        "gemm_ms_over_2x_step": round(in_step["gemm_ms"] / two_x_ms, 3),
    }
    text = json.dumps(result, indent=2)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
