"""ULAP benchmark, one run: batch-1 local-path latency (p50/p90) for a single predictor and K = 2 and 4
member ensembles, both views at 224^2, float32 torch eager vs the ONNX Runtime path, and training samples/s.

    .venv/bin/python bench/bench_ulap.py [--threads 2] [--repeats 100] [--out reports/bench_ulap.json]

Goal: ensemble/single p50 <= 1.05 for K = 2 and K = 4 (the paper's Jetson overhead, App. B: 19.73 ms
single vs 20.72 ms ensemble). The K members run as one batched computation (StackedMembers); the
`*_per_member` paths run the members one after another (LocalPredictor(members="per-member")),
measured in the same run for before/after. Latency does not depend on the weights, so members are freshly initialized
(embedded-default preset). Backends: torch (float32 eager reference), onnx (float32 ONNX Runtime, one
graph), onnx-int8 (int8 predictor weights). `breakdown` times the ONNX encoder alone and the members
alone, counts FLOPs, states the ratio the FLOPs allow (see `ratio_bounds`) and the process CPU time per
call (`cpu_work`, robust to other load). Also the bulk encode
throughput (images/s, batch 8) of the torch encoder vs OnnxEncoder. The load average is recorded: on a
shared machine, other processes inflate every number.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from ulap.predictor.device import resolve_device  # noqa: E402
from ulap.predictor.encoders import make_encoder  # noqa: E402
from ulap.predictor.ensemble import Ensemble, MembersGraph  # noqa: E402
from ulap.predictor.local_path import LocalGraph, LocalPredictor, OnnxEncoder, _export, _session  # noqa: E402
from ulap.predictor.model import ULAP, preset_config  # noqa: E402
from ulap.training.checkpoint import TrainedMember  # noqa: E402
from ulap.training.dataset import Examples, NormStats, Partition  # noqa: E402
from ulap.training.trainer import TrainConfig, train_member  # noqa: E402

KS = (1, 2, 4)
GOAL_RATIO = 1.05


def log(msg: str) -> None:
    print(f"[bench_ulap] {msg}", file=sys.stderr, flush=True)


def make_member(config, seed: int) -> TrainedMember:
    torch.manual_seed(seed)
    state = {k: v.clone() for k, v in ULAP(config).state_dict().items()}
    d = config.action_dim
    stats = NormStats((0.0,) * d, (0.3,) * d, (0.0,) * config.proprio_dim, (1.0,) * config.proprio_dim,
                      (0.0,) * d, (0.3,) * d)
    return TrainedMember(config, stats, state)


def pct(times: list[float]) -> dict:
    ms = np.asarray(times) * 1e3
    return {"p50_ms": round(float(np.percentile(ms, 50)), 3), "p90_ms": round(float(np.percentile(ms, 90)), 3),
            "p10_ms": round(float(np.percentile(ms, 10)), 3), "n": int(ms.size)}


def latency(calls: dict, repeats: int, rounds: int = 10, warmup: int = 5) -> dict:
    """Blocks of calls per path (with warmup, so one runtime's idle spinning threads do not slow the
    next), repeated over `rounds` so that background load hits all paths alike."""
    times = {k: [] for k in calls}
    per_round = max(1, repeats // rounds)
    for _ in range(rounds):
        for name, call in calls.items():
            for i in range(warmup + per_round):
                t0 = time.perf_counter()
                call()
                if i >= warmup:
                    times[name].append(time.perf_counter() - t0)
    return {k: pct(v) for k, v in times.items()}


def flops(module, *args) -> int:
    from torch.utils.flop_counter import FlopCounterMode

    with FlopCounterMode(display=False) as counter, torch.no_grad():
        module(*args)
    return int(counter.get_total_flops())


def gemm_peak(threads: int) -> float:
    """Float32 GFLOP/s of torch's GEMM on the members' largest shape (116 x 192 @ 192 x 768): the best of
    400 calls (a peak; other load only lowers it)."""
    torch.set_num_threads(threads)
    a, b = torch.randn(116, 192), torch.randn(192, 768)
    for _ in range(50):
        a @ b
    ts = []
    for _ in range(400):
        t0 = time.perf_counter()
        a @ b
        ts.append(time.perf_counter() - t0)
    return 2 * 116 * 192 * 768 / float(np.min(ts)) / 1e9


def breakdown(encoder, members, config, threads: int, repeats: int, tmp: Path, rounds: int = 10,
              warmup: int = 5) -> dict:
    """Encoder alone and the K members alone (batched, and one after another: `members_per_member_k*`),
    each an ONNX Runtime session (as in local.onnx), timed side by side; FLOPs of each
    (torch.utils.flop_counter: matmul/conv FLOPs)."""
    rng = np.random.default_rng(1)
    pixels = rng.uniform(0, 255, (config.num_views, 3, 224, 224)).astype(np.float32)
    feed = {"features": rng.standard_normal((1, config.num_views, config.feature_dim, config.grid, config.grid))
            .astype(np.float32), "proprio": np.zeros((1, config.proprio_dim), np.float32),
            "history": np.zeros((1, config.horizon, config.action_dim), np.float32), "task": np.zeros(1, np.int64)}
    targs = tuple(torch.from_numpy(v) for v in feed.values())
    _export(encoder.module, (torch.from_numpy(pixels),), ["images"], ["features"], tmp / "encoder.onnx")
    enc = _session(tmp / "encoder.onnx", threads)
    calls = {"encoder": lambda: enc.run(None, {"images": pixels})}
    member_flops = {}
    for k in KS:
        ens = Ensemble(members[:k])
        _export(ens.stacked, targs, list(feed), ["chunks", "embeddings"], tmp / f"members{k}.onnx")
        sess = _session(tmp / f"members{k}.onnx", threads)
        calls[f"members_k{k}"] = lambda s=sess: s.run(None, feed)
        member_flops[k] = flops(ens.stacked, *targs)
        if k > 1:
            _export(MembersGraph(ens.graphs), targs, list(feed), ["chunks", "embeddings"], tmp / f"members{k}_pm.onnx")
            sess = _session(tmp / f"members{k}_pm.onnx", threads)
            calls[f"members_per_member_k{k}"] = lambda s=sess: s.run(None, feed)
    lat = latency(calls, repeats, rounds, warmup)
    enc_flops = flops(encoder.module, torch.from_numpy(pixels))
    out = {"onnx_ms_p50": {k: v["p50_ms"] for k, v in lat.items()},
           "onnx_ms_p10": {k: v["p10_ms"] for k, v in lat.items()},
           "mflop": {"encoder": round(enc_flops / 1e6, 1), **{f"members_k{k}": round(f / 1e6, 1)
                                                              for k, f in member_flops.items()}}}
    out["gflop_per_s_at_p10"] = {name: round(out["mflop"][name] / out["onnx_ms_p10"][name], 1) for name in out["mflop"]}
    return out


def cpu_work(encoder, members, config, threads: int, repeats: int, tmp: Path, rounds: int = 10,
             warmup: int = 5) -> dict:
    """Process CPU time per call of the whole local graph (encoder + K members), ONNX Runtime with
    idle spinning off so that only work is counted: far less disturbed by other load than wall time.
    Batched (StackedMembers) and per-member (MembersGraph) graphs, side by side."""
    import onnxruntime as ort

    rng = np.random.default_rng(2)
    feed = {"images": rng.uniform(0, 255, (config.num_views, 3, 224, 224)).astype(np.float32),
            "proprio": np.zeros((1, config.proprio_dim), np.float32),
            "history": np.zeros((1, config.horizon, config.action_dim), np.float32), "task": np.zeros(1, np.int64)}
    targs = tuple(torch.from_numpy(v) for v in feed.values())
    sessions = {}
    for k in KS:
        ens = Ensemble(members[:k])
        for kind, mod in (("batched", ens.stacked), ("per_member", MembersGraph(ens.graphs))):
            path = tmp / f"cpu_{kind}_k{k}.onnx"
            _export(LocalGraph(encoder.module, mod), targs, list(feed), ["chunks", "embeddings"], path)
            opts = ort.SessionOptions()
            opts.intra_op_num_threads, opts.inter_op_num_threads, opts.log_severity_level = threads, 1, 3
            opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
            sessions[f"{kind}_k{k}"] = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    cpu = {name: [] for name in sessions}
    for _ in range(rounds):
        for name, sess in sessions.items():
            for i in range(warmup + max(1, repeats // rounds)):
                c0 = time.process_time()
                sess.run(None, feed)
                if i >= warmup:
                    cpu[name].append(time.process_time() - c0)
    ms = {name: round(float(np.median(v)) * 1e3, 2) for name, v in cpu.items()}
    return {"cpu_ms_p50": ms, "cpu_ratio": {kind: {f"k{k}": round(ms[f"{kind}_k{k}"] / ms[f"{kind}_k1"], 3)
                                                    for k in KS[1:]} for kind in ("batched", "per_member")}}


def ratio_bounds(b: dict, peak: float) -> dict:
    """What the arithmetic allows for ensemble/single at batch 1 on these cores (times: p10 of `breakdown`,
    the least disturbed by other load):
    * flops: (F_enc + K F_m) / (F_enc + F_m), the ratio if every FLOP took the same time;
    * measured_parts: (encoder ms + members_K ms) / (encoder ms + members_1 ms);
    * at_gemm_peak: encoder + one member as measured, plus the K - 1 extra members' FLOPs at torch's peak
      float32 GEMM rate (an optimistic floor: attention, softmax, LayerNorm and GELU never reach it)."""
    m = b["mflop"]
    t = b["onnx_ms_p10"]
    single = t["encoder"] + t["members_k1"]
    out = {}
    for k in KS[1:]:
        extra = (k - 1) * m["members_k1"] * 1e6 / (peak * 1e9) * 1e3
        out[f"k{k}"] = {"flops": round((m["encoder"] + m[f"members_k{k}"]) / (m["encoder"] + m["members_k1"]), 3),
                        "measured_parts": round((t["encoder"] + t[f"members_k{k}"]) / single, 3),
                        "at_gemm_peak": round((single + extra) / single, 3)}
    return out


def training_throughput(config, threads: int, n: int = 384, epochs: int = 2) -> dict:
    rng = np.random.default_rng(0)
    h, da = config.horizon, config.action_dim
    ex = Examples(
        features=rng.standard_normal((n, config.num_views, config.feature_dim, config.grid, config.grid)).astype(np.float16),
        proprio=rng.standard_normal((n, config.proprio_dim)).astype(np.float32),
        history=rng.uniform(-1, 1, (n, h, da)).astype(np.float32), target=rng.uniform(-1, 1, (n, h, da)).astype(np.float32),
        mask=np.ones((n, h), bool), task=np.zeros(n, np.int64), episode=np.arange(n) // 8, step=np.zeros(n, np.int64),
        episode_ids=[f"e{i}" for i in range(n // 8)], episode_tasks=[0] * (n // 8))
    part = Partition(tuple(ex.episode_ids), (), ())
    member = train_member(ex, part, config, TrainConfig(epochs=epochs, batch_size=96, threads=threads, seed=0),
                          progress=lambda r: log(f"train epoch {r['epoch']}: {r['samples_per_s']:.1f} samples/s"))
    rates = [r["samples_per_s"] for r in member.curves]
    device = member.train_config["device"]
    return {"samples_per_s": round(float(max(rates)), 1), "per_epoch": [round(r, 1) for r in rates],
            "batch": 96, "examples": n, "device": device, "precision": "bf16-autocast" if device != "cpu" else "fp32"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=100, help="timed calls per path")
    ap.add_argument("--rounds", type=int, default=10, help="blocks the timed calls are split into, paths interleaved")
    ap.add_argument("--warmup", type=int, default=5, help="untimed calls before each block")
    ap.add_argument("--preset", default="embedded-default")
    ap.add_argument("--backends", default="torch,onnx,onnx-int8")
    ap.add_argument("--device", default="cpu", help="local-path device: cpu (default), cuda or auto")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--skip-before", action="store_true", help="skip the per-member (previous) graphs")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    config = preset_config(args.preset)
    load0 = os.getloadavg()
    encoder = make_encoder("efficientnet-lite0")
    members = [make_member(config, s) for s in range(1, max(KS) + 1)]
    rng = np.random.default_rng(0)
    obs = ([rng.integers(0, 256, (224, 224, 3), dtype=np.uint8) for _ in range(config.num_views)],
           rng.standard_normal(config.proprio_dim).astype(np.float32),
           rng.uniform(-1, 1, (config.horizon, config.action_dim)).astype(np.float32), 0)
    backends = tuple(args.backends.split(","))
    device = resolve_device(args.device)
    with tempfile.TemporaryDirectory() as tmp:
        log("exporting ONNX graphs")
        predictors = {}
        for backend in backends:
            for k in KS:
                predictors[f"{backend}_k{k}"] = LocalPredictor(encoder, members[:k], backend, args.threads,
                                                               onnx_dir=Path(tmp) / f"{backend}_k{k}", device=device)
                if backend in ("torch", "onnx") and not args.skip_before:
                    predictors[f"{backend}_per_member_k{k}"] = LocalPredictor(
                        encoder, members[:k], backend, args.threads, onnx_dir=Path(tmp) / f"{backend}_k{k}_pm",
                        device=device, members="per-member")
        log(f"latency: {args.repeats} calls per path, {len(predictors)} paths")
        lat = latency({name: (lambda lp=lp: lp.predict(*obs)) for name, lp in predictors.items()}, args.repeats,
                      args.rounds, args.warmup)
        ref = {k: Ensemble(members[:k], binarize=False) for k in KS}
        feats = encoder.encode(np.stack(obs[0]))[None]
        diffs = {}
        for name, lp in predictors.items():
            k = len(lp.ensemble)
            want = ref[k].combine(ref[k].member_chunks(feats, obs[1][None], obs[2][None], np.array([obs[3]]))[0])[0]
            diffs[name] = float(np.max(np.abs(lp.continuous(*obs) - want)))
        result = {"threads": args.threads, "repeats": args.repeats, "rounds": args.rounds, "warmup": args.warmup,
                  "preset": args.preset, "image_size": 224, "views": config.num_views, "device": device, "latency": lat, "max_abs_diff_vs_member_by_member_torch": diffs}
        ratios = {}
        for name in [n for n in predictors if n.endswith("_k1")]:
            base = name[:-3]
            ratios[base] = {f"k{k}": round(lat[f"{base}_k{k}"]["p50_ms"] / lat[name]["p50_ms"], 3) for k in KS[1:]}
        result["ensemble_over_single_p50"] = ratios
        result["goals"] = {b: {f"ensemble/single<={GOAL_RATIO} {kk}": r <= GOAL_RATIO for kk, r in v.items()}
                           for b, v in ratios.items()}
        for backend in backends:
            if f"{backend}_per_member_k1" in lat:
                result["goals"][backend]["single p50 <= per-member single p50"] = \
                    lat[f"{backend}_k1"]["p50_ms"] <= lat[f"{backend}_per_member_k1"]["p50_ms"]
        if device == "cpu":
            log("breakdown: encoder alone vs members alone (ONNX Runtime), FLOPs")
            b = breakdown(encoder, members, config, args.threads, args.repeats, Path(tmp), args.rounds, args.warmup)
            peak = gemm_peak(args.threads)
            b["torch_gemm_peak_gflop_per_s"] = round(peak, 1)
            b["ratio_bounds"] = ratio_bounds(b, peak)
            b["cpu_work"] = cpu_work(encoder, members, config, args.threads, args.repeats, Path(tmp), args.rounds,
                                     args.warmup)
            result["breakdown"] = b
        log("encode-stage throughput (batch 8)")
        fast_encoder = OnnxEncoder(encoder, Path(tmp) / "enc", args.threads, batch=8)
        frames = np.stack([obs[0][0]] * 16)
        encode = {}
        for name, enc in (("torch_eager", encoder), ("onnx", fast_encoder)):
            enc.encode(frames[:8])
            t0 = time.perf_counter()
            enc.encode(frames)
            encode[name] = round(len(frames) / (time.perf_counter() - t0), 1)
        result["encode_images_per_s"] = encode
    if not args.skip_train:
        log("training throughput (batch 96)")
        result["training"] = training_throughput(config, args.threads)
    result["loadavg_before_after"] = [round(load0[0], 2), round(os.getloadavg()[0], 2)]
    text = json.dumps(result, indent=1)
    print(text)
    for name, r in ratios.items():
        print(f"ensemble/single p50 [{name}]: K=2 {r['k2']:.3f}, K=4 {r['k4']:.3f} "
              f"(single {lat[name + '_k1']['p50_ms']:.2f} ms, K=2 {lat[name + '_k2']['p50_ms']:.2f} ms, "
              f"K=4 {lat[name + '_k4']['p50_ms']:.2f} ms; goal <= {GOAL_RATIO})")
    if "breakdown" in result:
        b = result["breakdown"]
        t, m = b["onnx_ms_p50"], b["mflop"]
        print("encoder/member breakdown (ONNX Runtime, each part alone, p50 ms): encoder "
              f"{t['encoder']:.2f}; members batched K=1 {t['members_k1']:.2f}, K=2 {t['members_k2']:.2f}, "
              f"K=4 {t['members_k4']:.2f}; one after another K=2 {t['members_per_member_k2']:.2f}, "
              f"K=4 {t['members_per_member_k4']:.2f}")
        print(f"FLOPs: encoder {m['encoder']:.0f} MFLOP, one member {m['members_k1']:.0f} MFLOP "
              f"({100 * m['members_k1'] / (m['encoder'] + m['members_k1']):.0f} % of a single call); "
              f"torch float32 GEMM peak {b['torch_gemm_peak_gflop_per_s']:.1f} GFLOP/s")
        print(f"bounds from the arithmetic: {json.dumps(b['ratio_bounds'])}")
        for kk, r in b["ratio_bounds"].items():
            floor = r["at_gemm_peak"]   # the extra members' FLOPs cannot run faster than the GEMM peak
            verdict = (f"the goal <= {GOAL_RATIO} is out of reach in float32 on this CPU: the extra members' "
                       f"FLOPs at the GEMM peak alone give {floor:.2f}" if floor > GOAL_RATIO else
                       f"the arithmetic allows the goal <= {GOAL_RATIO} (floor {floor:.2f})")
            print(f"  {kk}: FLOP-proportional {r['flops']:.2f}, extra members at the GEMM peak "
                  f"{r['at_gemm_peak']:.2f}, parts as measured {r['measured_parts']:.2f}: {verdict}")
        print(f"CPU work per call, ensemble/single: {json.dumps(b['cpu_work']['cpu_ratio'])}")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
