"""One MCAP file per episode, written with the `mcap` package.

Channels (JSON messages with JSON schemas; cameras use foxglove.CompressedImage):
  /camera/agentview, /camera/eye_in_hand  PNG (default, lossless) or JPEG frames
  /state          {step, state[Ds]}           proprioception (robosuite: Ds = 8, LIBERO/openpi convention)
  /action         {step, action[Da], source}  every executed action and the branch that produced it
  /chunk          {decision, step, source, chunk[n][Da]}  every chunk a policy returned
  /initial_state  {state[...]}                flattened simulator state at reset (float64, exact)
Metadata record "episode": task, split, init id, seed, policy, success, steps, ... (JSON values).
Widths: Da and Ds are any benchmark's (ulap/sim/benchmark.py); the metadata records them as
`action_dim` / `state_dim` whenever they differ from robosuite's 7 / 8, which a file without
them has (every robosuite file keeps its bytes). The reader shapes the arrays by them.
Log times come from the step index (step x control period), never the wall clock, and the
records are written in a fixed order, so the same episode always gives a byte-identical file.
"""
from __future__ import annotations

import base64
import io
import json
from pathlib import Path

import numpy as np
from mcap.reader import NonSeekingReader
from mcap.writer import CompressionType, Writer
from PIL import Image

from ulap.io.observation import IMAGE, WRIST_IMAGE

MAGIC = b"\x89MCAP0\r\n"
LEGACY_DIMS = {"action_dim": 7, "state_dim": 8}   # robosuite's widths: assumed when the metadata has none
LIBRARY = "ulap-episodes/1"
CAMERA_TOPICS = {IMAGE: "/camera/agentview", WRIST_IMAGE: "/camera/eye_in_hand"}
_NUM = {"type": "number"}
_SCHEMAS = {
    "foxglove.CompressedImage": {"type": "object", "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "frame_id": {"type": "string"}, "format": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"}}},
    "ulap.State": {"type": "object", "properties": {"step": {"type": "integer"},
                                                    "state": {"type": "array", "items": _NUM}}},
    "ulap.Action": {"type": "object", "properties": {"step": {"type": "integer"}, "source": {"type": "string"},
                                                     "action": {"type": "array", "items": _NUM}}},
    "ulap.Chunk": {"type": "object", "properties": {
        "decision": {"type": "integer"}, "step": {"type": "integer"}, "source": {"type": "string"},
        "chunk": {"type": "array", "items": {"type": "array", "items": _NUM}}}},
    "ulap.InitialState": {"type": "object", "properties": {"state": {"type": "array", "items": _NUM}}},
}
_TOPICS = [(CAMERA_TOPICS[IMAGE], "foxglove.CompressedImage"), (CAMERA_TOPICS[WRIST_IMAGE], "foxglove.CompressedImage"),
           ("/state", "ulap.State"), ("/action", "ulap.Action"), ("/chunk", "ulap.Chunk"),
           ("/initial_state", "ulap.InitialState")]


def _dumps(obj) -> bytes:
    return json.dumps(obj, separators=(",", ":"), sort_keys=True, allow_nan=False).encode()


def encode_image(img: np.ndarray, fmt: str = "png", quality: int = 95) -> bytes:
    """Deterministic PNG (zlib level 1) or JPEG bytes of an RGB uint8 image."""
    buf = io.BytesIO()
    if fmt == "png":
        Image.fromarray(np.asarray(img, dtype=np.uint8)).save(buf, "PNG", compress_level=1)
    elif fmt == "jpeg":
        Image.fromarray(np.asarray(img, dtype=np.uint8)).save(buf, "JPEG", quality=int(quality))
    else:
        raise ValueError(f"episodes: image format must be 'png' or 'jpeg', got {fmt!r}")
    return buf.getvalue()


def image_format_of(data: bytes) -> str:
    """'png' or 'jpeg' from the file signature, else 'unknown'."""
    return "png" if data.startswith(b"\x89PNG") else "jpeg" if data.startswith(b"\xff\xd8") else "unknown"


def decode_image(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def episode_bytes(episode: dict, *, image_format: str = "png", jpeg_quality: int = 95) -> bytes:
    """The MCAP file of an episode record: EpisodeResult.to_dict() plus a "metadata" dict."""
    if hasattr(episode, "to_dict"):
        episode = episode.to_dict()
    meta = dict(episode.get("metadata") or {})
    for k in ("success", "steps", "decisions", "schedule", "vla_calls", "local_calls"):
        if k in episode:
            meta[k] = episode[k]
    meta.setdefault("control_freq", 20)
    meta["image_format"] = image_format
    dims = _widths(episode, meta)
    for key, n in dims.items():
        if n != LEGACY_DIMS[key]:
            meta[key] = n
    period = int(round(1e9 / float(meta["control_freq"])))
    msgs = []  # (log_time, topic order, seq, topic, payload)

    def add(step: int, topic: str, payload: bytes, order: int):
        msgs.append((int(step) * period, order, len(msgs), topic, payload))

    add(0, "/initial_state", _dumps({"state": np.asarray(episode["initial_state"], np.float64).tolist()}), 0)
    for fr in episode.get("frames") or []:
        for key, topic in CAMERA_TOPICS.items():
            t = int(fr["step"]) * period
            raw = fr[key] if isinstance(fr[key], bytes) else None   # already encoded (imports): kept as is
            add(fr["step"], topic, _dumps({
                "timestamp": {"sec": t // 10**9, "nsec": t % 10**9}, "frame_id": topic.rsplit("/", 1)[-1],
                "format": image_format if raw is None else image_format_of(raw),
                "data": base64.b64encode(raw if raw is not None else
                                         encode_image(fr[key], image_format, jpeg_quality)).decode()}), 1)
    states = episode.get("states")
    if states is not None:
        for step, st in enumerate(np.asarray(states, np.float32)):
            add(step, "/state", _dumps({"step": step, "state": st.tolist()}), 2)
    else:
        for fr in episode.get("frames") or []:
            add(fr["step"], "/state", _dumps({"step": int(fr["step"]), "state": np.asarray(fr["state"]).tolist()}), 2)
    for ch in episode.get("chunks") or []:
        add(ch["step"], "/chunk", _dumps({"decision": int(ch["decision"]), "step": int(ch["step"]),
                                          "source": ch["source"],
                                          "chunk": np.asarray(ch["chunk"], np.float32).tolist()}), 3)
    sources = episode.get("sources")
    sources = "" if sources is None else "".join(str(c) for c in sources)
    for step, act in enumerate(np.asarray(episode["actions"], np.float32).reshape(-1, dims["action_dim"])):
        add(step, "/action", _dumps({"step": step, "action": act.tolist(), "source": str(sources[step])}), 4)
    msgs.sort(key=lambda m: (m[0], m[1], m[2]))

    buf = io.BytesIO()
    w = Writer(buf, compression=CompressionType.ZSTD)
    w.start(profile="", library=LIBRARY)
    schema_ids = {name: w.register_schema(name, "jsonschema", _dumps(s)) for name, s in _SCHEMAS.items()}
    chan = {topic: w.register_channel(topic, "json", schema_ids[schema]) for topic, schema in _TOPICS}
    counts: dict[str, int] = {}
    for log_time, _, _, topic, payload in msgs:
        counts[topic] = counts.get(topic, 0) + 1
        w.add_message(chan[topic], log_time=log_time, data=payload, publish_time=log_time, sequence=counts[topic])
    meta["message_counts"] = {t: counts.get(t, 0) for t, _ in _TOPICS}
    w.add_metadata("episode", {k: json.dumps(v, sort_keys=True, default=_json_default) for k, v in sorted(meta.items())})
    w.finish()
    return buf.getvalue()


def _widths(episode: dict, meta: dict) -> dict:
    """{action_dim, state_dim} of an episode: from its arrays, else its metadata, else robosuite's;
    arrays that disagree with the metadata are a one-line ValueError."""
    out = {}
    for key, arr in (("action_dim", episode.get("actions")), ("state_dim", episode.get("states"))):
        a = None if arr is None else np.asarray(arr)
        n = int(a.shape[1]) if a is not None and a.ndim == 2 and a.shape[0] else None
        if n is None and key == "state_dim":
            fr = [np.asarray(f["state"]) for f in episode.get("frames") or []]
            n = int(fr[0].shape[0]) if fr else None
        given = meta.get(key)
        if n is not None and given is not None and int(given) != n:
            raise ValueError(f"episodes: metadata says {key} {given}, the episode's arrays have {n}")
        out[key] = n if n is not None else int(given if given is not None else LEGACY_DIMS[key])
    return out


def _json_default(v):
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, np.ndarray):
        return v.tolist()
    raise TypeError(f"episodes: metadata value of type {type(v).__name__} is not JSON-serializable")




def read_episode(path, *, images: bool = True, encoded: bool = False) -> dict:
    """Arrays and metadata of an episode file; a truncated or corrupt file is a one-line ValueError.

    images: decode camera frames into uint8 [F, s, s, 3] arrays; encoded: also return the
    compressed bytes of each frame under "<camera key>_encoded" (list of bytes)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ValueError(f"{path}: cannot read episode file ({e.strerror or e})") from None
    if len(data) < 2 * len(MAGIC) or not data.startswith(MAGIC) or not data.endswith(MAGIC):
        raise ValueError(f"{path}: not a complete MCAP file (truncated or corrupt)")
    try:
        reader = NonSeekingReader(io.BytesIO(data), validate_crcs=True)
        by_topic: dict[str, list] = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            by_topic.setdefault(channel.topic, []).append((message.log_time, json.loads(message.data)))
        reader = NonSeekingReader(io.BytesIO(data), validate_crcs=True)
        meta_recs = [m for m in reader.iter_metadata() if m.name == "episode"]
        if len(meta_recs) != 1:
            raise ValueError("no 'episode' metadata record")
        meta = {k: json.loads(v) for k, v in meta_recs[0].metadata.items()}
        counts = meta.get("message_counts", {})
        for topic, n in counts.items():
            if len(by_topic.get(topic, [])) != n:
                raise ValueError(f"{topic} has {len(by_topic.get(topic, []))} messages, metadata says {n}")
        return _assemble(by_topic, meta, images, encoded)
    except ValueError as e:
        raise ValueError(f"{path}: corrupt episode file ({e})") from None
    except Exception as e:  # mcap raises its own record/CRC/EOF errors
        raise ValueError(f"{path}: corrupt episode file ({type(e).__name__}: {e})") from None


def _assemble(by_topic: dict, meta: dict, images: bool, encoded: bool) -> dict:
    period = int(round(1e9 / float(meta.get("control_freq", 20))))
    msgs = {t: [m for _, m in v] for t, v in by_topic.items()}
    acts = sorted(msgs.get("/action", []), key=lambda m: m["step"])
    states = sorted(msgs.get("/state", []), key=lambda m: m["step"])
    chunks = sorted(msgs.get("/chunk", []), key=lambda m: m["decision"])
    init = msgs.get("/initial_state", [])
    da, ds = (int(meta.get(k, LEGACY_DIMS[k])) for k in ("action_dim", "state_dim"))
    out = {"metadata": meta,
           "actions": np.asarray([m["action"] for m in acts], np.float32).reshape(-1, da),
           "sources": "".join(m["source"] for m in acts),
           "state_steps": np.asarray([m["step"] for m in states], np.int64),
           "states": np.asarray([m["state"] for m in states], np.float32).reshape(-1, ds),
           "chunk_steps": np.asarray([m["step"] for m in chunks], np.int64),
           "chunk_sources": "".join(m["source"] for m in chunks),
           "chunks": [np.asarray(m["chunk"], np.float32) for m in chunks],
           "initial_state": np.asarray(init[0]["state"] if init else [], np.float64)}
    for key, topic in CAMERA_TOPICS.items():
        frames = sorted(by_topic.get(topic, []), key=lambda m: m[0])
        out["frame_steps"] = np.asarray([t // period for t, _ in frames], np.int64)
        raw = [base64.b64decode(m["data"]) for _, m in frames] if (images or encoded) else []
        if images:
            out[key] = np.stack([decode_image(b) for b in raw]) if raw else np.zeros((0, 0, 0, 3), np.uint8)
        if encoded:
            out[key + "_encoded"] = raw
    return out
