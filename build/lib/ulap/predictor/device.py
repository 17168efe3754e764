"""Device names for training and the local path: `auto` (CUDA when torch.cuda.is_available(), else the
CPU), `cpu`, or `cuda[:N]` (an error where CUDA is unavailable)."""
from __future__ import annotations

from contextlib import contextmanager

import torch


@contextmanager
def torch_threads(n: int):
    """Run the block with torch at `n` intra-op threads and restore the process's count after: CPU results
    depend on the thread count, so a job fixes its own and leaves no process-global change behind (a job
    run in the main process must not change what a later stage computes)."""
    old = torch.get_num_threads()
    if old != int(n):
        torch.set_num_threads(int(n))
    try:
        yield
    finally:
        if torch.get_num_threads() != old:
            torch.set_num_threads(old)


class DeviceError(ValueError):
    """An unknown or unavailable device (one line)."""


def resolve_device(device: str = "auto") -> str:
    """"auto" -> "cuda" when torch.cuda.is_available(), else "cpu"; "cpu" and "cuda[:N]" pass through,
    the latter only when CUDA is available (and N names a visible device)."""
    name = str(device).strip().lower()
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return "cpu"
    if name == "cuda" or (name.startswith("cuda:") and name[5:].isdigit()):
        if not torch.cuda.is_available():
            raise DeviceError(f"device {device!r} requested but CUDA is not available")
        if ":" in name and int(name[5:]) >= torch.cuda.device_count():
            raise DeviceError(f"device {device!r}: only {torch.cuda.device_count()} CUDA device(s) visible")
        return name
    raise DeviceError(f"device {device!r}: expected 'auto', 'cpu' or 'cuda[:N]'")
