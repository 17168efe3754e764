"""The batch-1 local decision (paper §4.4 "A lightweight local fast path"): encode the current views
once (one batch of V views), run the K predictors on the shared features, average (App. B rules).

The K members run as one batched computation (`StackedMembers`, ulap/predictor/stacked.py: stacked
weights, one batched matmul per Linear, attention with K folded into the batch) after the one encoder
pass; `members="per-member"` runs them one after another instead (MembersGraph, the reference), and so
does a config StackedMembers does not implement (`LocalPredictor.fallback` says why).
Backends: `torch` (float32 eager, the reference); `onnx` (ONNX Runtime, float32: encoder and all K
members exported as ONE graph `local.onnx`, so one session and one thread pool serve the whole call;
two sessions back to back were ~2x slower here because each pool's idle spinning starves the other);
`onnx-int8` (one graph too, with the members one after another, because the dynamic quantizer only
handles 2-D weights: the predictors' MatMul/Gemm weights quantized to int8, encoder left float32).
Device (`device=`): `auto` runs on CUDA when torch.cuda.is_available() (torch backend; the onnx backend
when ONNX Runtime has its CUDA provider, else it stays on the CPU), `cpu`, or `cuda[:N]` (an error
where unavailable; onnx-int8 is CPU only); float32 on either device. Graphs are exported
deterministically into the caller's directory, or, without one, into a temporary folder that is removed
once ONNX Runtime has loaded them (no global caches, nothing left behind). Tolerances vs the torch reference
(tested) on the averaged, clipped actions before gripper binarization: ONNX_TOLERANCE (float32) and
INT8_TOLERANCE (int8), absolute, in action units.
`OnnxEncoder` is the same float32 encoder graph with a dynamic batch, for caching features in bulk.
"""
from __future__ import annotations

import contextlib
import copy
import io
import tempfile
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ulap.predictor.device import DeviceError, resolve_device, torch_threads
from ulap.predictor.encoders import FrozenEncoder, check_images, resize_batch
from ulap.predictor.ensemble import MEMBER_PATHS, Ensemble, EnsembleError, MembersGraph, combine_chunks
from ulap.predictor.stacked import StackedMembers

ONNX_TOLERANCE = 1e-3   # float32 ONNX vs float32 torch (measured ~1e-7)
INT8_TOLERANCE = 2e-2   # int8 predictor weights (measured ~3e-3 with action std 0.3-0.5)
BACKENDS = ("torch", "onnx", "onnx-int8")


class FastPathError(ValueError):
    """Bad fast-path configuration or input (one line)."""


class LocalGraph(nn.Module):
    """Pixels [V, 3, 224, 224] (float 0..255) -> encoder -> shared features [1, V, C, g, g] -> K members."""

    def __init__(self, encoder_module: nn.Module, members: nn.Module):
        super().__init__()
        self.encoder, self.members = encoder_module, members

    def forward(self, images, proprio, history, task, language=None):
        return self.members(self.encoder(images).unsqueeze(0), proprio, history, task, language)


def _export(module: nn.Module, args: tuple, names_in: list[str], names_out: list[str], path: Path | None,
            dynamic_axes: dict | None = None) -> bytes:
    """Deterministic legacy (TorchScript) ONNX export; the bytes depend only on the weights and shapes.
    Written to `path` unless it is None; returned either way."""
    buf = io.BytesIO()
    with warnings.catch_warnings(), torch.inference_mode(False), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(module.eval(), args, buf, input_names=names_in, output_names=names_out,
                          opset_version=17, dynamo=False, do_constant_folding=True, dynamic_axes=dynamic_axes)
    if path is not None:
        path.write_bytes(buf.getvalue())
    return buf.getvalue()


def export_onnx(encoder: FrozenEncoder, ensemble: Ensemble, directory, int8: bool = False,
                members: str = "batched") -> dict[str, Path]:
    """Write local.onnx (and local_int8.onnx with int8=True) into `directory`. local.onnx runs the members
    as `ensemble.local_members(members)` does (batched where the config allows); local_int8.onnx is
    quantized from the member-by-member graph (MembersGraph), because ONNX Runtime's dynamic quantizer
    only quantizes 2-D weight matrices, not stacked [K, in, out] ones."""
    c = ensemble.config
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"local": out / "local.onnx"}
    args = [torch.zeros(c.num_views, 3, 224, 224), torch.zeros(1, c.proprio_dim),
            torch.zeros(1, c.horizon, c.action_dim), torch.zeros(1, dtype=torch.long)]
    names = ["images", "proprio", "history", "task"]
    if c.language_dim is not None:
        args.append(torch.zeros(1, c.language_dim))
        names.append("language")
    module, _ = ensemble.local_members(members)
    _export(LocalGraph(encoder.module, module), tuple(args), names, ["chunks", "embeddings"], paths["local"])
    if int8:
        import onnx
        from onnxruntime.quantization import QuantType, quantize_dynamic

        paths["local_int8"] = out / "local_int8.onnx"
        per_member = onnx.load_from_string(_export(LocalGraph(encoder.module, MembersGraph(ensemble.graphs)),
                                                   tuple(args), names, ["chunks", "embeddings"], None))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            # 7-bit weights (reduce_range): on CPUs without VNNI (AVX2 only, as here) ONNX Runtime's u8s8
            # products saturate 16-bit intermediates with full-range weights (measured: 2.5e-2 from the
            # float path, over INT8_TOLERANCE; 7-bit: within it), and the graph must not depend on the CPU
            quantize_dynamic(per_member, str(paths["local_int8"]), weight_type=QuantType.QInt8, reduce_range=True,
                             op_types_to_quantize=["MatMul", "Gemm"])  # predictors only: Lite0 is all Conv
    return paths


def onnx_providers(device: str) -> list:
    """ONNX Runtime execution providers for a resolved device name ("cpu" or "cuda[:N]")."""
    if device == "cpu":
        return ["CPUExecutionProvider"]
    index = int(device.split(":")[1]) if ":" in device else 0
    return [("CUDAExecutionProvider", {"device_id": index}), "CPUExecutionProvider"]


def onnx_has_cuda() -> bool:
    import onnxruntime as ort

    return "CUDAExecutionProvider" in ort.get_available_providers()


@contextlib.contextmanager
def export_folder(directory):
    """`directory` (created, kept), or for None a temporary folder removed on exit: a session holds its
    graph in memory once built, so the exported file need not outlive it."""
    if directory is not None:
        Path(directory).mkdir(parents=True, exist_ok=True)
        yield Path(directory)
        return
    with tempfile.TemporaryDirectory(prefix="ulap-onnx-") as tmp:
        yield Path(tmp)


def _session(path: Path, threads: int, device: str = "cpu", arena: bool = True):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    opts.log_severity_level = 3
    # arena: ONNX Runtime's CPU arena keeps every activation buffer it grew for the session's life. The
    # local path (one observation) runs as fast without it and holds ~30 MB less per session (measured,
    # 2-member ULAP); the encoder's fixed batch of 8 views was slower without it (encode stage +37 %)
    opts.enable_cpu_mem_arena = arena
    return ort.InferenceSession(str(path), sess_options=opts, providers=onnx_providers(device))


class OnnxEncoder:
    """ONNX Runtime version of a FrozenEncoder (same `encode`, `name`, `feature_dim`, `grid`), for bulk
    feature caching; the graph is written to `directory/encoder.onnx` (None: a temporary folder, removed
    once the session is built)."""

    def __init__(self, encoder: FrozenEncoder, directory=None, threads: int = 2, batch: int = 8):
        self.name, self.feature_dim, self.grid, self.batch = encoder.name, encoder.feature_dim, encoder.grid, batch
        self.reference = encoder
        with export_folder(directory) as folder:
            path = folder / "encoder.onnx"
            _export(encoder.module, (torch.zeros(2, 3, 224, 224),), ["images"], ["features"], path,
                    dynamic_axes={"images": {0: "n"}, "features": {0: "n"}})
            self.session = _session(path, threads)

    def encode(self, images) -> np.ndarray:
        arr = check_images(images)
        out = []
        for i in range(0, len(arr), self.batch):
            pixels = resize_batch(torch.from_numpy(np.ascontiguousarray(arr[i:i + self.batch]))).numpy()
            out.append(self.session.run(None, {"images": pixels})[0])
        return np.concatenate(out).astype(np.float32, copy=False)


def _backend_device(device: str, backend: str) -> str:
    """The device a backend runs on: `auto` falls back to the CPU where the backend has no GPU path
    (int8 ONNX, or onnxruntime without CUDA); an explicit GPU request then fails in one line."""
    try:
        resolved = resolve_device(device)
    except DeviceError as exc:
        raise FastPathError(str(exc)) from None
    if resolved == "cpu" or backend == "torch" or (backend == "onnx" and onnx_has_cuda()):
        return resolved
    if str(device).strip().lower() != "auto":
        why = "is CPU only" if backend == "onnx-int8" else "needs onnxruntime's CUDAExecutionProvider"
        raise FastPathError(f"backend {backend!r} on device {device!r}: {backend} {why}")
    return "cpu"


class LocalPredictor:
    """`predict(images, state, history, task_index)` -> (chunk float32 [H, Da], embeddings float32
    [K, fusion_dim]).

    `images`: list of V uint8 [h, w, 3] views in the training order; `state`: [Dp]; `history`: the last H
    executed actions [H, Da]; embeddings row k is member k's unit-norm fusion vector (App. D risk).
    `members`: "batched" (StackedMembers) or "per-member" (MembersGraph); `self.members` is the path the
    float32 graph runs ("per-member" where the config cannot be stacked, `self.fallback` says why;
    onnx-int8 always runs its quantized per-member graph). `device`: "auto" (CUDA when available, see
    the module doc), "cpu" or "cuda[:N]"; `self.device` is the device the call runs on."""

    def __init__(self, encoder: FrozenEncoder, predictor, backend: str = "torch", threads: int = 2,
                 onnx_dir=None, device: str = "auto", members: str = "batched", **ensemble_kwargs):
        if backend not in BACKENDS:
            raise FastPathError(f"backend {backend!r}: expected one of {BACKENDS}")
        if members not in MEMBER_PATHS:
            raise FastPathError(f"members {members!r}: expected one of {MEMBER_PATHS}")
        resolved = _backend_device(device, backend)
        self.ensemble = predictor if isinstance(predictor, Ensemble) else Ensemble(predictor, **ensemble_kwargs)
        c = self.ensemble.config
        if encoder.feature_dim != c.feature_dim or encoder.grid != c.grid:
            raise FastPathError(f"feature width mismatch: encoder {encoder.name} gives {encoder.feature_dim} x "
                                f"{encoder.grid}^2, the predictor expects {c.feature_dim} x {c.grid}^2")
        self.encoder, self.backend, self.threads, self.device = encoder, backend, int(threads), resolved
        module, self.members = self.ensemble.local_members(members)
        self.fallback = self.ensemble.unstackable if members == "batched" and self.members != members else None
        if resolved == "cpu" or backend != "torch":
            self.graph = LocalGraph(encoder.module, module).eval()
        else:  # own copies on the GPU: the encoder and the ensemble stay usable on the CPU
            if isinstance(module, StackedMembers):
                module = StackedMembers(self.ensemble.graphs)
            else:
                module = copy.deepcopy(module)
            self.graph = LocalGraph(copy.deepcopy(encoder.module), module).eval().to(resolved)
        self.session = None
        if backend != "torch":   # onnx_dir None: exported into a temporary folder, removed once loaded
            with export_folder(onnx_dir) as folder:
                paths = export_onnx(encoder, self.ensemble, folder, int8=backend == "onnx-int8", members=members)
                self.session = _session(paths["local_int8" if backend == "onnx-int8" else "local"], self.threads,
                                        resolved, arena=False)

    def _pixels(self, images) -> np.ndarray:
        arr = check_images(images, "images")
        if arr.shape[0] != self.ensemble.config.num_views:
            raise FastPathError(f"images: got {arr.shape[0]} views, expected {self.ensemble.config.num_views}")
        if arr.shape[1:3] == (224, 224):
            return np.ascontiguousarray(arr.transpose(0, 3, 1, 2), dtype=np.float32)
        with torch_threads(self.threads):
            return resize_batch(torch.from_numpy(arr)).numpy()

    def predict(self, images, state, history, task_index: int, language=None):
        """(chunk [H, Da], member embeddings). Torch work (resizing, the eager graph) runs at `threads`, the
        process's thread count restored after (CPU results depend on it); only that work switches it,
        because a switch costs ~8 ms here (measured): the ONNX path on 224^2 views never touches torch."""
        c = self.ensemble.config
        pixels = self._pixels(images)
        proprio = np.asarray(state, np.float32).reshape(1, -1)
        hist = np.asarray(history, np.float32)[None]
        task = np.asarray([task_index], dtype=np.int64)
        lang = None if language is None else np.asarray(language, np.float32).reshape(1, -1)
        if proprio.shape != (1, c.proprio_dim) or hist.shape != (1, c.horizon, c.action_dim):
            raise FastPathError(f"state {proprio.shape[1:]} / history {hist.shape[1:]}: expected "
                                f"[{c.proprio_dim}] / [{c.horizon}, {c.action_dim}]")
        if not (0 <= task_index < c.num_tasks):
            raise FastPathError(f"task_index {task_index} outside [0, {c.num_tasks})")
        if (lang is None) != (c.language_dim is None):
            raise FastPathError(f"language: the predictor's language_dim is {c.language_dim}")
        if self.session is not None:
            feed = {"images": pixels, "proprio": proprio, "history": hist, "task": task}
            if lang is not None:
                feed["language"] = lang
            chunks, embs = self.session.run(None, feed)
        else:
            with torch_threads(self.threads), torch.inference_mode():
                args = [torch.from_numpy(x).to(self.device) for x in (pixels, proprio, hist, task)]
                lang_t = None if lang is None else torch.from_numpy(lang).to(self.device)
                chunks, embs = (t.cpu().numpy() for t in self.graph(*args, lang_t))
        e = self.ensemble
        chunk = combine_chunks(chunks[:, 0], e.low, e.high, e.gripper_dims, e.binarize, e.rotation_dims,
                               e.rotation_seq, e.gripper_bounds)
        return chunk.astype(np.float32), np.asarray(embs[:, 0], dtype=np.float32)

    def continuous(self, images, state, history, task_index: int, language=None) -> np.ndarray:
        """Averaged, clipped actions before gripper binarization (for tolerance checks)."""
        keep = self.ensemble.binarize
        self.ensemble.binarize = False
        try:
            return self.predict(images, state, history, task_index, language)[0]
        finally:
            self.ensemble.binarize = keep


__all__ = ["LocalPredictor", "OnnxEncoder", "export_onnx", "FastPathError", "ONNX_TOLERANCE", "INT8_TOLERANCE",
           "EnsembleError", "MembersGraph", "StackedMembers", "onnx_providers"]
