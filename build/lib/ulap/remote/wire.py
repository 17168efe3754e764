"""Wire format of the openpi websocket policy protocol: msgpack with numpy arrays as tagged maps.

Same bytes as `openpi_client.msgpack_numpy` (written here from the protocol, not copied):
an ndarray travels as the map {b"__ndarray__": True, b"data": raw C-order bytes,
b"dtype": dtype.str, b"shape": [..]}, a numpy scalar as {b"__npgeneric__": True,
b"data": value.item(), b"dtype": dtype.str}. The tag keys are msgpack *bin* (bytes), as openpi
packs them; we also accept str tag keys on decode. Python floats/ints/str/bytes/lists/dicts
travel as plain msgpack. No pickle: object, void/structured, complex and datetime dtypes are
refused both ways, and decoded arrays are validated (dtype allow-list, byte count).

Also the key mapping between our in-process observation dict (ulap/policies/base.py) and the
LIBERO/openpi wire keys (`to_wire` / `from_wire`).
"""
from __future__ import annotations

import math
import re

import msgpack
import numpy as np

from ulap.io.observation import IMAGE, PRIVILEGED, PROMPT, STATE, TASK, WRIST_IMAGE

_ALLOWED_KINDS = "biufUS"   # bool, signed/unsigned int, float, fixed-width str / bytes
_DTYPE_RE = re.compile(r"^[<>|=]?[biufUS]\d{1,4}$")   # e.g. '<f4', '|u1', '|b1', '<U12'
_MAX_NDIM = 32

RESET_KEY = "__reset__"     # our protocol extension (see ulap/remote/server.py)

# In-process observation key -> wire key (openpi LIBERO example: examples/libero/main.py).
WIRE_KEYS = {IMAGE: "observation/image", WRIST_IMAGE: "observation/wrist_image",
             STATE: "observation/state", PROMPT: "prompt", TASK: "task"}
_FROM_WIRE = {v: k for k, v in WIRE_KEYS.items()}
PRIVILEGED_PREFIX = "privileged/"


class WireError(ValueError):
    """A value cannot be encoded, or a received frame is not a valid protocol message."""


def _check_dtype(dt: np.dtype, where: str) -> None:
    if dt.kind not in _ALLOWED_KINDS or dt.fields is not None or dt.subdtype is not None:
        raise WireError(f"{where}: dtype {dt.str!r} is not allowed on the wire "
                        f"(expected bool, int, uint, float or fixed-width str/bytes)")


def _pack_default(obj):
    """msgpack `default` hook: numpy arrays and scalars -> tagged maps."""
    if isinstance(obj, np.ndarray):
        _check_dtype(obj.dtype, "encode")
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        _check_dtype(obj.dtype, "encode")
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise WireError(f"encode: values of type {type(obj).__name__} cannot travel on the wire")


def encode(message: dict) -> bytes:
    """Pack a dict (nested dicts/lists, numpy arrays and scalars, str, numbers) into one frame."""
    if not isinstance(message, dict):
        raise WireError(f"encode: a message must be a dict, got {type(message).__name__}")
    try:
        return msgpack.packb(message, default=_pack_default, use_bin_type=True)
    except WireError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        raise WireError(f"encode: {exc}") from None


def _tag(obj: dict, name: str):
    return obj.get(name.encode(), obj.get(name))


def _decode_dtype(raw, where: str) -> np.dtype:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    if not isinstance(raw, str) or not _DTYPE_RE.match(raw):
        raise WireError(f"{where}: dtype {raw!r} is not allowed on the wire "
                        f"(expected a simple dtype string such as '<f4' or '|u1')")
    dt = np.dtype(raw)
    _check_dtype(dt, where)
    return dt


def _unpack_hook(obj: dict):
    """msgpack `object_hook`: tagged maps -> validated numpy values; other maps unchanged."""
    if _tag(obj, "__ndarray__") is not None:
        dt = _decode_dtype(_tag(obj, "dtype"), "decode ndarray")
        data, shape = _tag(obj, "data"), _tag(obj, "shape")
        if not isinstance(data, bytes):
            raise WireError("decode ndarray: field 'data' must be bytes")
        if (not isinstance(shape, (list, tuple)) or len(shape) > _MAX_NDIM
                or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)):
            raise WireError(f"decode ndarray: field 'shape' must be a list of at most {_MAX_NDIM} "
                            f"non-negative ints, got {shape!r}")
        want = math.prod(shape) * dt.itemsize
        if len(data) != want:
            raise WireError(f"decode ndarray: {len(data)} data bytes, expected {want} for shape "
                            f"{tuple(shape)} and dtype {dt.str}")
        # Copy: a writable array owning its memory, like the arrays an in-process env returns.
        return np.frombuffer(data, dtype=dt).reshape(shape).copy()
    if _tag(obj, "__npgeneric__") is not None:
        dt = _decode_dtype(_tag(obj, "dtype"), "decode npgeneric")
        data = _tag(obj, "data")
        if not isinstance(data, (bool, int, float, str, bytes)):
            raise WireError(f"decode npgeneric: field 'data' has type {type(data).__name__}")
        try:
            return dt.type(data)
        except (TypeError, ValueError, OverflowError) as exc:
            raise WireError(f"decode npgeneric: {exc}") from None
    return obj


def decode(frame) -> dict:
    """Unpack one binary frame into a dict; WireError for anything that is not a valid message."""
    if not isinstance(frame, (bytes, bytearray, memoryview)):
        raise WireError(f"decode: expected a binary frame, got {type(frame).__name__}")
    try:
        msg = msgpack.unpackb(frame, object_hook=_unpack_hook, raw=False)
    except WireError:
        raise
    except Exception as exc:   # msgpack raises several unrelated types for corrupt input
        raise WireError(f"decode: not a valid msgpack message ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0] if str(exc) else 'no detail'})") from None
    if not isinstance(msg, dict):
        raise WireError(f"decode: a message must be a map, got {type(msg).__name__}")
    return msg


def to_wire(obs: dict, *, extras: bool = True) -> dict:
    """In-process observation -> wire dict (LIBERO/openpi keys).

    With `extras`, also sends `task` and each privileged entry as `privileged/<name>` (our
    server understands them; a plain openpi server would only see unknown keys). Other keys
    pass through under their own name."""
    out = {}
    for key, value in obs.items():
        if key == PRIVILEGED:
            if not extras or value is None:
                continue
            if not isinstance(value, dict):
                raise WireError(f"to_wire: observation[{PRIVILEGED!r}] must be a dict")
            for name, item in value.items():   # unchanged: float64 and types survive exactly
                out[PRIVILEGED_PREFIX + str(name)] = item
        elif key == TASK and not extras:
            continue
        elif key in WIRE_KEYS:
            out[WIRE_KEYS[key]] = value
        elif key == RESET_KEY or key in _FROM_WIRE or key.startswith(PRIVILEGED_PREFIX):
            raise WireError(f"to_wire: observation key {key!r} collides with a wire key")
        else:
            out[key] = value
    return out


def from_wire(msg: dict) -> dict:
    """Wire dict -> in-process observation (inverse of `to_wire`)."""
    obs: dict = {}
    privileged: dict = {}
    for key, value in msg.items():
        if not isinstance(key, str):
            raise WireError(f"from_wire: observation keys must be str, got {type(key).__name__}")
        if key in _FROM_WIRE:
            obs[_FROM_WIRE[key]] = value
        elif key.startswith(PRIVILEGED_PREFIX):
            privileged[key[len(PRIVILEGED_PREFIX):]] = value
        else:
            obs[key] = value
    if privileged:
        obs[PRIVILEGED] = privileged
    return obs
