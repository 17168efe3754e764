"""Wire format of the Isaac-GR00T policy server protocol, and the key mapping to this project's observations.

Protocol (written from the public Isaac-GR00T sources, gr00t/policy/server_client.py and the older
gr00t/eval/service.py; no code taken from them): ZeroMQ REQ/REP, one msgpack message each way.
A request is {"endpoint": name, "data": {...} (only for endpoints with input), "api_token": str
(only when the server has one)}. Endpoints: `ping` -> {"status": "ok", "message": ...};
`get_modality_config` -> {modality: ModalityConfig} for "video", "state", "action", "language";
`reset` with data {"options": dict | None} -> dict; `get_action` with data {"observation": obs,
"options": dict | None} -> [action, info] (a Python tuple on the server, a msgpack array on the
wire); `kill` stops the server. Any failure is answered with {"error": str}.

Observations (`Gr00tPolicy.check_observation`): {"video": {key: uint8 (B, T, H, W, 3)},
"state": {key: float32 (B, T, D)}, "language": {key: [[str]] (B x T)}}, T = len(delta_indices) of
that modality. Actions: {key: float32 (B, horizon, D)}, horizon = len(action delta_indices).

Three observation layouts (`LAYOUTS`), one per server kind users run:
- "nested": N1.6 `Gr00tPolicy` behind `PolicyServer` (gr00t/policy/server_client.py), as above.
- "flat": N1.6 `Gr00tSimPolicyWrapper` (`run_gr00t_server.py --use-sim-policy-wrapper`, NVIDIA's
  LIBERO / sim evaluation server): keys "video.<k>" (B, T, H, W, 3), "state.<k>" (B, T, D), the
  language key itself with a list of B strings; answers [{"action.<k>": (B, horizon, D)}, info].
  Its modality config is the wrapped policy's, so it looks exactly like a "nested" server's.
- "n1.5": N1.5 `RobotInferenceServer` (gr00t/eval/service.py): get_action's `data` is the flat
  observation itself (no "observation"/"options" wrapper), unbatched as NVIDIA's N1.5 clients send
  it ("video.<k>" (T, H, W, 3), "state.<k>" (T, D), language [str]); the reply is the action map
  alone, {"action.<k>": (horizon, D)}; no `reset` endpoint; modality keys carry their prefix
  ("video.image", "state.x", "action.x"). `config_prefixed` tells such a config apart.
A ModalityConfig carries
`delta_indices` and `modality_keys` (plus normalization / action-representation hints), but no
dimensions: state and action widths are declared in `GrootMapping` and checked on every reply.

Two array encodings exist across GR00T releases; both decode here, either encodes:
- "npy": {"__ndarray_class__": True, "as_npy": bytes written by np.save(allow_pickle=False)},
  ModalityConfig as {"__ModalityConfig_class__": True, "as_json": JSON text} (N1.5 reads it with
  json.loads; a map is accepted on decode);
- "msgpack-numpy": the msgpack-numpy package's {b"nd": True, b"type": dtype.str, b"kind": b"",
  b"shape": [...], b"data": raw bytes} (scalars {b"nd": False, b"type", b"data"}),
  ModalityConfig as {"__ModalityConfig__": True, "as_json": dict}.
A server that mixes them fails (it leaves the other encoding's maps undecoded), so `GrootPolicy`
picks the encoding from the ModalityConfig tag the server used (codec "auto").
No pickle: npy payloads load with allow_pickle=False and every decoded dtype goes through the same
allow-list as the openpi wire (ulap/remote/wire.py).
"""
from __future__ import annotations

import io
import json
import math
import tomllib
from pathlib import Path
from typing import Literal

import msgpack
import numpy as np
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_validator,
)

from ulap.io.observation import IMAGE, PRIVILEGED, PROMPT, STATE, TASK, WRIST_IMAGE
from ulap.remote.wire import WireError, _check_dtype, _decode_dtype

NPY = "npy"
MSGPACK_NUMPY = "msgpack-numpy"
CODECS = (NPY, MSGPACK_NUMPY)
NESTED, FLAT, N15 = "nested", "flat", "n1.5"
LAYOUTS = (NESTED, FLAT, N15)
AUTO = "auto"
MODALITIES = ("video", "state", "action", "language")
_PREFIXED = ("video", "state", "action")   # modalities whose N1.5 modality keys carry "<modality>."
_MC_TAGS = {"__ModalityConfig_class__": NPY, "__ModalityConfig__": MSGPACK_NUMPY}
_MAX_NDIM = 32
EXTRA_KEY = "ulap"   # our extension inside an observation / ping reply (a real GR00T server ignores it)


class GrootWireError(WireError):
    """A value cannot be encoded, or a received message is not a valid GR00T-protocol message."""


# ---- ModalityConfig --------------------------------------------------------------------------
class ModalityConfig(BaseModel):
    """GR00T's ModalityConfig as plain data (the fields its server sends; unknown ones are kept)."""
    model_config = ConfigDict(extra="allow")
    delta_indices: list[int]
    modality_keys: list[str]
    sin_cos_embedding_keys: list[str] | None = None
    mean_std_embedding_keys: list[str] | None = None
    action_configs: list[dict] | None = None

    @property
    def horizon(self) -> int:
        return len(self.delta_indices)


def _modality_config(raw, where: str) -> ModalityConfig:
    if isinstance(raw, (bytes, str)):
        try:
            raw = json.loads(raw)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise GrootWireError(f"{where}: field 'as_json' is not valid JSON ({exc})") from None
    if not isinstance(raw, dict):
        raise GrootWireError(f"{where}: field 'as_json' must be a map, got {type(raw).__name__}")
    try:
        return ModalityConfig.model_validate(raw)
    except ValidationError as exc:
        raise GrootWireError(f"{where}: {first_error(exc)}") from None


# ---- encode ----------------------------------------------------------------------------------
def _npy_bytes(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr, allow_pickle=False)
    return buf.getvalue()


def encode(message, codec: str = NPY) -> bytes:
    """Pack one message (dicts, lists, str, numbers, numpy arrays / scalars, ModalityConfig)."""
    if codec not in CODECS:
        raise GrootWireError(f"encode: codec {codec!r}, expected one of {CODECS}")

    def default(obj):
        if isinstance(obj, np.ndarray):
            _check_dtype(obj.dtype, "encode")
            if codec == NPY:
                return {"__ndarray_class__": True, "as_npy": _npy_bytes(np.ascontiguousarray(obj))}
            return {b"nd": True, b"type": obj.dtype.str, b"kind": b"", b"shape": list(obj.shape),
                    b"data": np.ascontiguousarray(obj).tobytes()}
        if isinstance(obj, np.generic):
            _check_dtype(obj.dtype, "encode")
            if codec == NPY:   # the npy-era serializer has no scalar form: plain msgpack value
                return obj.item()
            return {b"nd": False, b"type": obj.dtype.str, b"data": obj.tobytes()}
        if isinstance(obj, ModalityConfig):
            if codec == NPY:
                return {"__ModalityConfig_class__": True, "as_json": obj.model_dump_json()}
            return {"__ModalityConfig__": True, "as_json": obj.model_dump()}
        if isinstance(obj, tuple):
            return list(obj)
        raise GrootWireError(f"encode: values of type {type(obj).__name__} cannot travel on the wire")

    try:
        return msgpack.packb(message, default=default, use_bin_type=True)
    except GrootWireError:
        raise
    except WireError as exc:
        raise GrootWireError(str(exc)) from None
    except (TypeError, ValueError, OverflowError) as exc:
        raise GrootWireError(f"encode: {exc}") from None


# ---- decode ----------------------------------------------------------------------------------
def _get(obj: dict, name: str):
    return obj.get(name, obj.get(name.encode()))


def _has(obj: dict, name: str) -> bool:
    return name in obj or name.encode() in obj


def _load_npy(data) -> np.ndarray:
    if not isinstance(data, bytes):
        raise GrootWireError("decode ndarray: field 'as_npy' must be bytes")
    if not data.startswith(b"\x93NUMPY"):
        raise GrootWireError("decode ndarray: field 'as_npy' is not an .npy payload")
    try:
        arr = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as exc:   # bad header, truncated data, object dtype (pickle refused)
        raise GrootWireError(f"decode ndarray: field 'as_npy' unreadable ({type(exc).__name__}: "
                             f"{str(exc).splitlines()[0] if str(exc) else 'no detail'})") from None
    if not isinstance(arr, np.ndarray):
        raise GrootWireError("decode ndarray: field 'as_npy' does not hold one array")
    _check_dtype(arr.dtype, "decode ndarray")
    return np.ascontiguousarray(arr)


def _load_nd(obj: dict):
    dt = _decode_dtype(_get(obj, "type"), "decode ndarray")
    data = _get(obj, "data")
    if not isinstance(data, bytes):
        raise GrootWireError("decode ndarray: field 'data' must be bytes")
    if _get(obj, "nd") is False:   # numpy scalar
        if len(data) != dt.itemsize:
            raise GrootWireError(f"decode scalar: {len(data)} data bytes, expected {dt.itemsize}")
        return np.frombuffer(data, dtype=dt)[0]
    kind = _get(obj, "kind")
    if kind not in (b"", "", None):
        raise GrootWireError(f"decode ndarray: field 'kind' is {kind!r}; structured and object "
                             f"arrays are not allowed on the wire")
    shape = _get(obj, "shape")
    if (not isinstance(shape, (list, tuple)) or len(shape) > _MAX_NDIM
            or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape)):
        raise GrootWireError(f"decode ndarray: field 'shape' must be a list of at most {_MAX_NDIM} "
                             f"non-negative ints, got {shape!r}")
    want = math.prod(shape) * dt.itemsize
    if len(data) != want:
        raise GrootWireError(f"decode ndarray: {len(data)} data bytes, expected {want} for shape "
                             f"{tuple(shape)} and dtype {dt.str}")
    return np.frombuffer(data, dtype=dt).reshape(shape).copy()


def decode(frame, seen: set | None = None):
    """Unpack one message; arrays become writable numpy arrays, ModalityConfig maps become
    `ModalityConfig`. `seen` (if given) collects the codecs whose ModalityConfig tag occurred."""
    if not isinstance(frame, (bytes, bytearray, memoryview)):
        raise GrootWireError(f"decode: expected bytes, got {type(frame).__name__}")

    def hook(obj: dict):
        if _has(obj, "__ndarray_class__"):
            return _load_npy(_get(obj, "as_npy"))
        if _has(obj, "nd") and _has(obj, "type") and _has(obj, "data"):
            return _load_nd(obj)
        for tag, codec in _MC_TAGS.items():
            if _has(obj, tag):
                if seen is not None:
                    seen.add(codec)
                return _modality_config(_get(obj, "as_json"), "decode ModalityConfig")
        return obj

    try:
        return msgpack.unpackb(bytes(frame), object_hook=hook, raw=False)
    except GrootWireError:
        raise
    except WireError as exc:
        raise GrootWireError(str(exc)) from None
    except Exception as exc:   # msgpack raises several unrelated types for corrupt input
        raise GrootWireError(f"decode: not a valid msgpack message ({type(exc).__name__}: "
                             f"{str(exc).splitlines()[0] if str(exc) else 'no detail'})") from None


def first_error(exc: ValidationError) -> str:
    """One line from a pydantic ValidationError: `loc: message`."""
    err = exc.errors()[0]
    loc = ".".join(str(p) for p in err.get("loc", ())) or "value"
    return f"{loc}: {err.get('msg', 'invalid')}"


# ---- the mapping between our observation / action layout and a GR00T embodiment ---------------
class KeyDim(BaseModel):
    """One GR00T state or action key and its width D."""
    model_config = ConfigDict(extra="forbid", frozen=True)
    key: str = Field(min_length=1)
    dim: int = Field(ge=1)


class GrootMapping(BaseModel):
    """Which GR00T keys carry our observation (IMAGE, WRIST_IMAGE, STATE, PROMPT) and action columns.

    Plain data (a manifest or a JSON/TOML file can hold it): `state` lists GR00T state keys whose
    concatenation, in this order, is our STATE vector; `action` lists the action keys whose
    concatenation is our action columns. Entries are {"key": k, "dim": d} or "k:d".
    `layout` is one of `LAYOUTS` or "auto" (the client finds it at connect; a server serves
    "nested"); `probe_image_size` is the (H, W) of the blank frames a connect-time probe sends."""
    model_config = ConfigDict(extra="forbid", frozen=True)
    primary_video: str = Field("image", min_length=1)
    wrist_video: str | None = "wrist_image"
    state: tuple[KeyDim, ...]
    action: tuple[KeyDim, ...]
    language: str = Field("annotation.human.action.task_description", min_length=1)
    layout: Literal["auto", "nested", "flat", "n1.5"] = AUTO
    probe_image_size: tuple[int, int] = (256, 256)   # NVIDIA's LIBERO evaluation renders 256 x 256
    state_dim: int = Field(8, ge=1)    # our STATE width (ulap/policies/base.py)
    action_dim: int = Field(7, ge=1)
    action_low: tuple[float, ...] | None = None    # None: [-1, 1] per column (PolicyMetadata default)
    action_high: tuple[float, ...] | None = None
    truncate_chunk: bool = False       # use the first H of a longer server horizon

    @field_validator("state", "action", mode="before")
    @classmethod
    def _entries(cls, value):
        if isinstance(value, (list, tuple)):
            out = []
            for item in value:
                if isinstance(item, str) and ":" in item:
                    key, _, dim = item.rpartition(":")
                    try:
                        item = {"key": key, "dim": int(dim)}
                    except ValueError:
                        raise ValueError(f"entry {item!r}: expected 'key:dim' with an integer dim") from None
                out.append(item)
            return out
        return value

    @model_validator(mode="after")
    def _consistent(self):
        for name, entries, want in (("state", self.state, self.state_dim),
                                    ("action", self.action, self.action_dim)):
            if not entries:
                raise ValueError(f"{name}: at least one key")
            keys = [e.key for e in entries]
            if len(set(keys)) != len(keys):
                raise ValueError(f"{name}: duplicate keys {keys}")
            total = sum(e.dim for e in entries)
            if total != want:
                raise ValueError(f"{name}: key dims sum to {total}, expected {name}_dim={want}")
        if self.wrist_video == self.primary_video:
            raise ValueError("wrist_video: must differ from primary_video")
        for name, b in (("action_low", self.action_low), ("action_high", self.action_high)):
            if b is not None and len(b) != self.action_dim:
                raise ValueError(f"{name}: {len(b)} values, expected action_dim={self.action_dim}")
        if (self.action_low is None) != (self.action_high is None):
            raise ValueError("action_low / action_high: give both or neither")
        if min(self.probe_image_size) < 1:
            raise ValueError(f"probe_image_size: {self.probe_image_size}, expected two sizes >= 1")
        return self

    @property
    def video_keys(self) -> list[str]:
        return [self.primary_video] + ([self.wrist_video] if self.wrist_video else [])

    def _layout(self, layout: str | None) -> str:
        """The layout a call works in: the given one, else the mapping's ("auto" serves "nested")."""
        layout = layout or self.layout
        if layout == AUTO:
            return NESTED
        if layout not in LAYOUTS:
            raise ValueError(f"layout {layout!r}: expected one of {', '.join(LAYOUTS)}")
        return layout

    # ---- client side: our observation -> GR00T observation ----------------------------------
    def observation(self, obs: dict, *, images: bool = True, extras: dict | None = None,
                    layout: str | None = None) -> dict:
        """Our observation dict -> a one-frame GR00T observation in this layout: batch 1 for
        "nested" / "flat", unbatched (T=1 first) for "n1.5", as NVIDIA's N1.5 clients send it."""
        layout = self._layout(layout)
        video, state = {}, {}
        if images:
            for our, key in ((IMAGE, self.primary_video), (WRIST_IMAGE, self.wrist_video)):
                if key is None:
                    continue
                if our not in obs:
                    raise ValueError(f"observation: no {our!r} for GR00T video key {key!r}")
                img = np.asarray(obs[our])
                if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
                    raise ValueError(f"observation[{our!r}]: {img.dtype} {img.shape}, expected uint8 "
                                     f"[h, w, 3] for GR00T video key {key!r}")
                video[key] = img[None] if layout == N15 else img[None, None]
        if STATE not in obs:
            raise ValueError(f"observation: no {STATE!r} for the GR00T state keys")
        vec = np.asarray(obs[STATE], dtype=np.float32).reshape(-1)
        if vec.shape[0] != self.state_dim:
            raise ValueError(f"observation[{STATE!r}]: {vec.shape[0]} values, the GR00T mapping "
                             f"concatenates state_dim={self.state_dim}")
        i = 0
        for e in self.state:
            shape = (1, e.dim) if layout == N15 else (1, 1, e.dim)
            state[e.key] = np.ascontiguousarray(vec[i:i + e.dim].reshape(shape))
            i += e.dim
        prompt = str(obs.get(PROMPT, ""))
        if layout == NESTED:
            out = {"video": video, "state": state, "language": {self.language: [[prompt]]}}
        else:
            out = {f"video.{k}": v for k, v in video.items()}
            out.update({f"state.{k}": v for k, v in state.items()})
            out[self.language] = [prompt]
        if extras:
            out[EXTRA_KEY] = extras
        return out

    def request_data(self, observation: dict, layout: str | None = None) -> dict:
        """get_action's `data`: {"observation", "options"} (N1.6), the observation itself (N1.5)."""
        if self._layout(layout) == N15:
            return observation
        return {"observation": observation, "options": None}

    # ---- server side: GR00T observation -> our observation -----------------------------------
    def batched(self, msg, layout: str | None = None) -> bool:
        """Whether a received observation carries a batch axis (N1.5 takes both forms; N1.6 always)."""
        if self._layout(layout) != N15 or not isinstance(msg, dict):
            return True
        arr = msg.get(f"state.{self.state[0].key}")
        return not (isinstance(arr, np.ndarray) and arr.ndim == 2)

    def from_observation(self, msg, *, images: bool = True, layout: str | None = None) -> dict:
        """A batch-1 GR00T observation (or an unbatched one, N1.5) -> our observation (the last
        frame of each stream); one-line ValueError naming the field for anything missing or of
        the wrong shape."""
        layout = self._layout(layout)
        if not isinstance(msg, dict):
            raise ValueError(f"observation: expected a map, got {type(msg).__name__}")
        flat = layout != NESTED
        batched = self.batched(msg, layout)
        lead, shown = ((1,), "1, ") if batched else ((), "")

        def field(modality: str, key: str):
            if flat:
                name = key if modality == "language" else f"{modality}.{key}"
                if name not in msg:
                    raise ValueError(f"observation: missing key {name!r} (layout {layout!r} sends "
                                     f"flat keys; got {sorted(map(str, msg))[:8]})")
                return msg[name], f"observation[{name!r}]"
            group = msg.get(modality)
            if not isinstance(group, dict):
                raise ValueError(f"observation: missing map {modality!r} (layout 'nested'; got "
                                 f"{sorted(map(str, msg))[:8]})")
            if key not in group:
                raise ValueError(f"observation.{modality}: missing key {key!r} (got {sorted(group)})")
            return group[key], f"observation.{modality}.{key}"

        def last(arr):   # the last frame of the first batch item
            return arr[0, -1] if batched else arr[-1]

        obs: dict = {}
        for our, key in ((IMAGE, self.primary_video), (WRIST_IMAGE, self.wrist_video)):
            if key is None or not images:
                continue
            arr, where = field("video", key)
            if not isinstance(arr, np.ndarray) or arr.dtype != np.uint8 or arr.ndim != 4 + batched \
                    or arr.shape[:len(lead)] != lead or arr.shape[-1] != 3:
                raise ValueError(f"{where}: {_describe(arr)}, expected uint8 ({shown}T, H, W, 3)")
            obs[our] = np.ascontiguousarray(last(arr))
        parts = []
        for e in self.state:
            arr, where = field("state", e.key)
            if not isinstance(arr, np.ndarray) or arr.ndim != 2 + batched \
                    or arr.shape[:len(lead)] != lead or arr.shape[-1] != e.dim \
                    or (arr.dtype != np.float32 and not (layout == N15 and arr.dtype.kind == "f")):
                want = "float" if layout == N15 else "float32"
                raise ValueError(f"{where}: {_describe(arr)}, expected {want} ({shown}T, {e.dim})")
            parts.append(last(arr))
        obs[STATE] = np.concatenate(parts).astype(np.float32)
        lang, where = field("language", self.language)
        if flat:   # [str]: one per batch item (N1.6) or per frame (unbatched N1.5)
            if isinstance(lang, np.ndarray) and lang.dtype.kind == "U":
                lang = lang.tolist()
            if isinstance(lang, str) and layout == N15:
                lang = [lang]
            ok = isinstance(lang, (list, tuple)) and len(lang) >= 1 and isinstance(lang[-1], str)
            text = (lang[0] if batched else lang[-1]) if ok else None
        else:      # [[str]]: batch x time
            ok = (isinstance(lang, list) and len(lang) >= 1 and isinstance(lang[0], list)
                  and len(lang[0]) >= 1 and isinstance(lang[0][-1], str))
            text = lang[0][-1] if ok else None
        if not ok:
            raise ValueError(f"{where}: expected {'[str]' if flat else '[[str]]'}, got {lang!r:.80}")
        obs[PROMPT] = text
        ext = msg.get(EXTRA_KEY)
        if isinstance(ext, dict):
            if isinstance(ext.get("task"), str):
                obs[TASK] = ext["task"]
            if isinstance(ext.get(PRIVILEGED), dict):
                obs[PRIVILEGED] = dict(ext[PRIVILEGED])
        return obs

    # ---- actions --------------------------------------------------------------------------
    def action_dict(self, chunk: np.ndarray, layout: str | None = None, batched: bool = True) -> dict:
        """Our chunk [H, action_dim] -> {key: float32 (1, H, d)} in this layout ((H, d) for an
        unbatched N1.5 request)."""
        layout = self._layout(layout)
        chunk = np.asarray(chunk, dtype=np.float32)
        out, i = {}, 0
        for e in self.action:
            name = e.key if layout == NESTED else f"action.{e.key}"
            part = chunk[:, i:i + e.dim]
            out[name] = np.ascontiguousarray(part[None] if batched else part)
            i += e.dim
        return out

    def chunk_from(self, action, horizon: int, layout: str | None = None) -> np.ndarray:
        """{key: (1, T, d)} (or (T, d) from an N1.5 server) -> float32 [T, action_dim];
        ValueError naming the field otherwise."""
        layout = self._layout(layout)
        if not isinstance(action, dict):
            raise ValueError(f"reply: action must be a map, got {type(action).__name__}")
        parts = []
        for e in self.action:
            name = e.key if e.key in action else f"action.{e.key}"
            if name not in action:
                raise ValueError(f"reply: action key {e.key!r} missing (got {sorted(map(str, action))})")
            arr = action[name]
            where = f"reply action[{name!r}]"
            if layout == N15 and isinstance(arr, np.ndarray) and arr.ndim == 2:
                arr = arr[None]   # N1.5 answers an unbatched request unbatched
            if not isinstance(arr, np.ndarray) or arr.ndim != 3 or arr.shape[0] != 1 \
                    or arr.shape[2] != e.dim or arr.shape[1] != horizon:
                raise ValueError(f"{where}: {_describe(arr)}, expected (1, {horizon}, {e.dim})"
                                 + (f" or ({horizon}, {e.dim})" if layout == N15 else ""))
            if arr.dtype.kind != "f":
                raise ValueError(f"{where}: dtype {arr.dtype}, expected float")
            parts.append(arr[0])
        chunk = np.concatenate(parts, axis=1).astype(np.float32)
        if not np.all(np.isfinite(chunk)):
            raise ValueError("reply: actions contain NaN or inf")
        return chunk

    def modality_config(self, chunk_length: int, layout: str | None = None) -> dict[str, ModalityConfig]:
        """What a GR00T server of this embodiment answers to get_modality_config (one frame); an
        N1.5 server names its keys with the modality prefix."""
        n15 = self._layout(layout) == N15

        def keys(modality: str, names) -> list[str]:
            return [f"{modality}.{k}" if n15 else k for k in names]

        return {"video": ModalityConfig(delta_indices=[0], modality_keys=keys("video", self.video_keys)),
                "state": ModalityConfig(delta_indices=[0],
                                        modality_keys=keys("state", [e.key for e in self.state])),
                "action": ModalityConfig(delta_indices=list(range(int(chunk_length))),
                                         modality_keys=keys("action", [e.key for e in self.action])),
                "language": ModalityConfig(delta_indices=[0], modality_keys=[self.language])}

    def dims(self) -> dict:
        return {"state": {e.key: e.dim for e in self.state}, "action": {e.key: e.dim for e in self.action}}

    def check_server(self, config, chunk_length: int | None, dims: dict | None = None) -> int:
        """Check a get_modality_config reply against this mapping; return the action horizon.
        Modality keys are compared without an N1.5 "<modality>." prefix. One-line ValueError
        naming the modality and key on a mismatch."""
        if not isinstance(config, dict):
            raise ValueError(f"get_modality_config: expected a map, got {type(config).__name__}")
        for modality in MODALITIES:
            mc = config.get(modality)
            if not isinstance(mc, ModalityConfig):
                raise ValueError(f"get_modality_config: no ModalityConfig for {modality!r} "
                                 f"(got {sorted(map(str, config))})")
        prefixed = config_prefixed(config)
        want = {"video": self.video_keys, "state": [e.key for e in self.state],
                "action": [e.key for e in self.action], "language": [self.language]}
        served = {m: [k.removeprefix(f"{m}.") if prefixed and m in _PREFIXED else k
                      for k in config[m].modality_keys] for m in MODALITIES}
        for modality, keys in want.items():
            have = served[modality]
            for key in keys:
                if key not in have:
                    raise ValueError(f"{modality} key {key!r} is not served (server {modality} keys: "
                                     f"{config[modality].modality_keys})")
        for modality in ("video", "state", "language"):
            t = config[modality].horizon
            if t != 1:
                raise ValueError(f"{modality} horizon is {t} (delta_indices "
                                 f"{config[modality].delta_indices}); GrootPolicy sends the current "
                                 f"frame only (1)")
        extra = [k for k in served["state"] if k not in want["state"]]
        if extra:
            raise ValueError(f"state keys {extra} are served but not mapped (the server needs every "
                             f"state key)")
        horizon = config["action"].horizon
        if chunk_length is not None and (horizon < chunk_length
                                          or (horizon > chunk_length and not self.truncate_chunk)):
            raise ValueError(f"action horizon is {horizon}, expected chunk_length={chunk_length}"
                             + ("" if horizon < chunk_length else " (set truncate_chunk)"))
        if isinstance(dims, dict):   # only our server sends widths (a ping extension)
            for modality in ("state", "action"):
                served_dims = dims.get(modality) or {}
                for e in getattr(self, modality):
                    if e.key in served_dims and served_dims[e.key] != e.dim:
                        raise ValueError(f"{modality} key {e.key!r} has dim {served_dims[e.key]}, the "
                                         f"mapping declares {e.dim}")
        return horizon


def config_prefixed(config: dict) -> bool:
    """Whether a modality config names its video / state / action keys "<modality>.<key>", as an
    Isaac-GR00T N1.5 server does (N1.6 servers, plain or sim-wrapped, name them "<key>")."""
    keys = [(m, k) for m in _PREFIXED if isinstance(config.get(m), ModalityConfig)
            for k in config[m].modality_keys]
    return bool(keys) and all(k.startswith(f"{m}.") for m, k in keys)


def _describe(value) -> str:
    if isinstance(value, np.ndarray):
        return f"{value.dtype} {value.shape}"
    return type(value).__name__


# GR00T's LIBERO Panda embodiment layout (two views "image" / "wrist_image"; x, y, z, roll, pitch,
# yaw, gripper: the keys of gr00t/eval/sim/LIBERO/libero_env.py), which has the same widths as this
# project's STATE (eef pos 3 + axis-angle 3 + gripper qpos 2) and action. One entry per layout:
# "libero_panda" finds it at connect, the others name it (and skip the connect-time probe's guess).
_LIBERO_PANDA = {"state": ("x:1", "y:1", "z:1", "roll:1", "pitch:1", "yaw:1", "gripper:2"),
                 "action": ("x:1", "y:1", "z:1", "roll:1", "pitch:1", "yaw:1", "gripper:1")}
MAPPINGS: dict[str, GrootMapping] = {
    "libero_panda": GrootMapping(**_LIBERO_PANDA),
    "libero_panda_nested": GrootMapping(**_LIBERO_PANDA, layout=NESTED),   # N1.6 Gr00tPolicy server
    "libero_panda_sim": GrootMapping(**_LIBERO_PANDA, layout=FLAT),        # --use-sim-policy-wrapper
    "libero_panda_n15": GrootMapping(**_LIBERO_PANDA, layout=N15),         # N1.5 inference service
}
DEFAULT_MAPPING = "libero_panda"


def load_mapping(spec=None) -> GrootMapping:
    """A GrootMapping from None (the default), a built-in name, a .json/.toml path, a dict, or itself."""
    if spec is None:
        spec = DEFAULT_MAPPING
    if isinstance(spec, GrootMapping):
        return spec
    if isinstance(spec, str):
        if spec in MAPPINGS:
            return MAPPINGS[spec]
        path = Path(spec)
        if path.suffix not in (".json", ".toml"):
            raise ValueError(f"groot mapping {spec!r}: not a built-in ({', '.join(sorted(MAPPINGS))}) "
                             f"nor a .json/.toml file")
        try:
            text = path.read_text()
            spec = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
        except OSError as exc:
            raise ValueError(f"groot mapping {path}: cannot read ({exc.strerror})") from None
        except (json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
            raise ValueError(f"groot mapping {path}: not valid {path.suffix[1:]} "
                             f"({str(exc).splitlines()[0]})") from None
    if not isinstance(spec, dict):
        raise ValueError(f"groot mapping: expected a name, a path or a map, got {type(spec).__name__}")
    try:
        return GrootMapping.model_validate(spec)
    except ValidationError as exc:
        raise ValueError(f"groot mapping: {first_error(exc)}") from None
