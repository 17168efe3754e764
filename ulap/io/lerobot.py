"""LeRobot dataset format v3.0: write our episodes as a dataset, read a dataset's episodes back.

Format facts (huggingface/lerobot, `lerobot/datasets/utils.py`, `lerobot_dataset.py` and
`v30/convert_dataset_v21_to_v30.py`, codebase version "v3.0"):
  meta/info.json                 codebase_version, fps, features {name: {dtype, shape, names[, info]}},
                                 total_episodes/frames/tasks, splits {"train": "0:N"}, chunks_size,
                                 data_files_size_in_mb, video_files_size_in_mb, data_path, video_path
  meta/tasks.parquet             pandas frame: index = task text, column task_index
  meta/episodes/chunk-000/file-000.parquet  one row per episode: episode_index, tasks, length,
                                 dataset_from_index/to_index, data/chunk_index, data/file_index,
                                 videos/<key>/{chunk_index,file_index,from_timestamp,to_timestamp},
                                 meta/episodes/{chunk_index,file_index}, stats/<feature>/<stat>
  meta/stats.json                per feature: min, max, mean, std, count, q01, q10, q50, q90, q99
                                 (images: per channel, shape [3, 1, 1], scaled to [0, 1])
  data/chunk-000/file-000.parquet  one row per frame: the features (a shape-[1] feature is a scalar
                                 column, a vector a fixed-size list, an image a struct {bytes, path}),
                                 timestamp, frame_index, episode_index, index, task_index
  videos/<key>/chunk-000/file-000.mp4  every episode's frames of one camera, back to back

A row here is one control step (fps = the control frequency). Our MCAP episodes record camera
frames every `stride` steps (and at decision boundaries); the steps in between repeat the last
recorded frame, and `ulap.frame_recorded` says which rows carry a recorded frame. Columns beyond
LeRobot's: `action.source` (V = VLA, L = local predictor, H = hold, per step), `ulap.frame_recorded`;
in meta/episodes `ulap/*` (the episode's MCAP metadata, initial simulator state, returned chunks,
final state, collect row and initial-state record), so our own exports import back exactly.

Images are stored as the episode file's encoded bytes (JPEG or PNG, never re-encoded), or as mp4
through an ffmpeg executable (lossy: an import of a video dataset re-encodes decoded frames).
"""
from __future__ import annotations

import importlib.util
import io
import json
import os
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from PIL import Image

from ulap.io.observation import IMAGE, WRIST_IMAGE

CODEBASE_VERSION = "v3.0"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
TASKS_PATH = "meta/tasks.parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
CHUNKS_SIZE, DATA_FILE_MB, VIDEO_FILE_MB = 1000, 100, 200    # lerobot's DEFAULT_* sizes
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)                    # lerobot compute_stats.DEFAULT_QUANTILES

# our feature names (the defaults of the manifest's [collect.lerobot] table)
PRIMARY, WRIST = "observation.images.front", "observation.images.wrist"
STATE, ACTION, SUCCESS = "observation.state", "action", "next.success"
DONE, SOURCE, RECORDED = "next.done", "action.source", "ulap.frame_recorded"
STATE_NAMES = ["eef_x", "eef_y", "eef_z", "eef_axis_angle_x", "eef_axis_angle_y", "eef_axis_angle_z",
               "gripper_qpos_0", "gripper_qpos_1"]          # ulap/io/observation.py STATE
ACTION_NAMES = ["dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"]   # OSC_POSE delta + gripper
STATE_DIM, ACTION_DIM = len(STATE_NAMES), len(ACTION_NAMES)
DEFAULT_KEYS = {"timestamp": "float32", "frame_index": "int64", "episode_index": "int64", "index": "int64",
                "task_index": "int64"}


class DatasetError(ValueError):
    """A malformed or unsupported dataset (one line: file or episode, feature, what was expected)."""


# ---- video through an ffmpeg executable -----------------------------------------------------------

def find_ffmpeg() -> str | None:
    """An ffmpeg executable: $ULAP_FFMPEG, `ffmpeg` on PATH, or imageio-ffmpeg's bundled binary."""
    exe = os.environ.get("ULAP_FFMPEG") or shutil.which("ffmpeg")
    if exe:
        return exe
    spec = importlib.util.find_spec("imageio_ffmpeg")   # its wheel ships a static binary in binaries/
    if spec is None or not spec.submodule_search_locations:
        return None
    found = sorted(Path(next(iter(spec.submodule_search_locations))).glob("binaries/ffmpeg-*"))
    return str(found[0]) if found else None


def _video_codec(ffmpeg: str) -> tuple[str, str]:
    """(encoder, codec name in info.json): libx264 if this ffmpeg has it, else MPEG-4 part 2."""
    out = subprocess.run([ffmpeg, "-hide_banner", "-encoders"], capture_output=True, text=True, check=False).stdout
    return ("libx264", "h264") if " libx264 " in out else ("mpeg4", "mpeg4")


def encode_video(frames, path: Path, fps: int, size: tuple[int, int], ffmpeg: str) -> str:
    """RGB uint8 frames (an iterable of [h, w, 3]) -> mp4 at `fps`, one thread, bit-exact flags."""
    h, w = size
    enc, codec = _video_codec(ffmpeg)
    path.parent.mkdir(parents=True, exist_ok=True)
    cmd = [ffmpeg, "-v", "error", "-y", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}", "-r", str(fps),
           "-i", "-", "-c:v", enc, "-pix_fmt", "yuv420p", "-g", "2", "-threads", "1", "-fflags", "+bitexact",
           "-flags:v", "+bitexact", "-map_metadata", "-1"]
    cmd += ["-crf", "18"] if enc == "libx264" else ["-q:v", "2"]
    proc = subprocess.Popen(cmd + [str(path)], stdin=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        for fr in frames:
            proc.stdin.write(np.ascontiguousarray(fr, dtype=np.uint8).tobytes())
        proc.stdin.close()
    except BrokenPipeError:
        pass
    err = proc.stderr.read().decode(errors="replace").strip()
    if proc.wait() != 0:
        raise DatasetError(f"{path}: ffmpeg failed ({err.splitlines()[-1] if err else 'exit ' + str(proc.returncode)})")
    return codec


def decode_video_frames(path: Path, size: tuple[int, int], wanted: set[int], ffmpeg: str) -> tuple[dict, int]:
    """({frame number: RGB [h, w, 3]} for the wanted frame numbers, total frames) of an mp4 file."""
    h, w = size
    # every decoded frame once, none duplicated or dropped (-fps_mode since ffmpeg 5.1, -vsync before)
    sync = ["-fps_mode", "passthrough"] if "fps_mode" in subprocess.run(
        [ffmpeg, "-hide_banner", "-h", "full"], capture_output=True, text=True, check=False).stdout else ["-vsync", "0"]
    cmd = [ffmpeg, "-v", "error", "-i", str(path), "-f", "rawvideo", "-pix_fmt", "rgb24", "-s", f"{w}x{h}",
           *sync, "-"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    n, out, nbytes = 0, {}, h * w * 3
    while True:
        buf = proc.stdout.read(nbytes)
        if len(buf) < nbytes:
            break
        if n in wanted:
            out[n] = np.frombuffer(buf, np.uint8).reshape(h, w, 3).copy()
        n += 1
    err = proc.stderr.read().decode(errors="replace").strip()
    if proc.wait() != 0:
        raise DatasetError(f"{path}: ffmpeg cannot decode it ({err.splitlines()[-1] if err else 'exit ' + str(proc.returncode)})")
    return out, n


# ---- writing ---------------------------------------------------------------------------------------

@dataclass
class ExportEpisode:
    """One episode as read from its MCAP file, plus what the dataset says about it."""
    task: str                       # our task id
    instruction: str                # LeRobot's task: the language instruction
    episode: dict                   # ulap.io.episodes.read_episode(..., images=False, encoded=True)
    success: bool
    row: dict | None = None         # the collect stage's episodes.csv row (collect artifacts)
    record: dict | None = None      # the collect stage's initial-state record
    extra: dict = field(default_factory=dict)   # more per-episode columns, e.g. ulap/condition


def _stats(values: np.ndarray) -> dict:
    """LeRobot's per-feature statistics over axis 0 (quantiles exact here, histogram-approximated there)."""
    v = np.asarray(values, np.float64).reshape(len(values), -1)
    out = {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0), "count": np.array([len(v)])}
    for q in QUANTILES:
        out[f"q{round(q * 100):02d}"] = np.quantile(v, q, axis=0)
    return {k: x.tolist() for k, x in out.items()}


def _image_stats(images: np.ndarray) -> dict:
    """Per-channel stats of uint8 [N, h, w, 3] images, scaled to [0, 1], shape [3, 1, 1]."""
    px = images.reshape(-1, 3).astype(np.float64) / 255.0
    out = {k: np.asarray(v).reshape(3, 1, 1).tolist() if k != "count" else [len(images)]
           for k, v in _stats(px).items()}
    return out


def _struct_images(col: list[bytes]) -> pa.Array:
    return pa.array([{"bytes": b, "path": None} for b in col],
                    type=pa.struct([("bytes", pa.binary()), ("path", pa.string())]))


CAMERAS = {PRIMARY: IMAGE, WRIST: WRIST_IMAGE}     # LeRobot image key -> our observation key


def write_dataset(episodes: list[ExportEpisode], out: Path, *, fps: int, media: str = "auto",
                  robot_type: str = "panda") -> dict:
    """Write `episodes` as a LeRobot v3.0 dataset in `out` (created; must be empty or absent).

    media: "images" (encoded bytes in the parquet), "video" (mp4 per camera; needs ffmpeg) or
    "auto" (video when an ffmpeg executable is found, else images). Returns a summary dict."""
    out = Path(out)
    ffmpeg = _media(out, media)
    use_video = ffmpeg is not None
    episodes = [e for e in episodes if len(e.episode["actions"])]   # a LeRobot episode has >= 1 frame
    if not episodes:
        raise DatasetError(f"{out}: no episode with at least one step to export")

    tasks: dict[str, int] = {}
    for e in episodes:
        tasks.setdefault(e.instruction, len(tasks))
    cols: dict[str, list] = {k: [] for k in (STATE, ACTION, PRIMARY, WRIST, SOURCE, SUCCESS, DONE, RECORDED,
                                             *DEFAULT_KEYS)}
    ep_rows, video_frames, size = [], {k: [] for k in CAMERAS}, None
    index = 0
    for ei, e in enumerate(episodes):
        T = len(e.episode["actions"])
        steps, size = _checked_episode(ei, e, size)
        _append_frames(cols, video_frames if use_video else None, ei, e, steps, index, tasks[e.instruction], fps)
        ep_rows.append(_episode_row(ei, e, steps, index, cols, fps, use_video))
        index += T

    features, video_info = _features(size, out, fps, ffmpeg, video_frames)
    data_path = out / DATA_PATH.format(chunk_index=0, file_index=0)
    data_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(_data_table(features, cols), data_path)

    ep_path = out / EPISODES_PATH.format(chunk_index=0, file_index=0)
    ep_path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(ep_rows), ep_path)
    _write_tasks(out / TASKS_PATH, tasks)

    info = {"codebase_version": CODEBASE_VERSION, "robot_type": robot_type, "total_episodes": len(episodes),
            "total_frames": index, "total_tasks": len(tasks), "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILE_MB, "video_files_size_in_mb": VIDEO_FILE_MB, "fps": int(fps),
            "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if use_video else None, "features": features}
    (out / INFO_PATH).write_text(json.dumps(info, indent=4) + "\n")
    (out / STATS_PATH).write_text(json.dumps(_dataset_stats(cols, episodes), indent=4) + "\n")
    return {"episodes": len(episodes), "frames": index, "tasks": len(tasks), "media": "video" if use_video else "images",
            "codec": next(iter(video_info.values()))["video.codec"] if video_info else None}


def _media(out: Path, media: str) -> str | None:
    """The ffmpeg executable the export encodes videos with, or None for images in the parquet."""
    if out.exists() and any(out.iterdir()):
        raise DatasetError(f"{out}: output directory is not empty")
    if media not in ("auto", "images", "video"):
        raise DatasetError(f"media: expected auto, images or video, got {media!r}")
    ffmpeg = find_ffmpeg() if media in ("auto", "video") else None
    if media == "video" and ffmpeg is None:
        raise DatasetError("media video: no ffmpeg executable (set ULAP_FFMPEG, put ffmpeg on PATH, "
                           "or install imageio-ffmpeg)")
    return ffmpeg


def _checked_episode(ei: int, e: ExportEpisode, size):
    """(camera frame steps, frame size [h, w]) of one episode: a frame at step 0, a state at every
    step, every camera's frames of the size the earlier episodes had."""
    ep, T = e.episode, len(e.episode["actions"])
    where = f"episode {ei} ({ep['metadata'].get('init_id', '?')})"
    steps = [int(s) for s in ep["frame_steps"]]
    if not steps or steps[0] != 0:
        raise DatasetError(f"{where}: no camera frame recorded at step 0")
    st_steps = [int(s) for s in ep["state_steps"]]
    if st_steps[:T] != list(range(T)):
        raise DatasetError(f"{where}: /state must hold every step 0..{T - 1}, has {len(st_steps)} steps")
    for k, v in CAMERAS.items():
        dims = Image.open(io.BytesIO(ep[v + "_encoded"][0])).size
        size = size or (dims[1], dims[0])
        if (dims[1], dims[0]) != size:
            raise DatasetError(f"{where}: {k} frames are {dims[1]}x{dims[0]}, earlier ones {size[0]}x{size[1]}")
    return steps, size


def _append_frames(cols: dict, video_frames: dict | None, ei: int, e: ExportEpisode, steps: list[int], index: int,
                   task_index: int, fps: int) -> None:
    """One row per step into `cols`: the last camera frame recorded at or before it (bytes, or a
    reference into `video_frames` when exporting video), state, action, source and the flags."""
    ep, T = e.episode, len(e.episode["actions"])
    enc = {k: ep[v + "_encoded"] for k, v in CAMERAS.items()}
    last = -1
    for t in range(T):
        while last + 1 < len(steps) and steps[last + 1] <= t:
            last += 1
        for k in CAMERAS:
            if video_frames is not None:
                video_frames[k].append((enc[k], last))
            else:
                cols[k].append(enc[k][last])
        cols[RECORDED].append(steps[last] == t)
        cols[STATE].append(ep["states"][t])
        cols[ACTION].append(ep["actions"][t])
        cols[SOURCE].append(ep["sources"][t])
        cols[SUCCESS].append(bool(e.success and t == T - 1))
        cols[DONE].append(t == T - 1)
        cols["timestamp"].append(np.float32(t / fps))
        cols["frame_index"].append(t)
        cols["episode_index"].append(ei)
        cols["index"].append(index + t)
        cols["task_index"].append(task_index)


def _episode_row(ei: int, e: ExportEpisode, steps: list[int], index: int, cols: dict, fps: int,
                 use_video: bool) -> dict:
    """The episode's meta/episodes row: LeRobot's indices and per-episode stats, and our ulap/ columns."""
    ep, T = e.episode, len(e.episode["actions"])
    meta = {k: v for k, v in ep["metadata"].items() if k != "message_counts"}
    row = {"episode_index": ei, "tasks": [e.instruction], "length": T,
           "data/chunk_index": 0, "data/file_index": 0, "dataset_from_index": index, "dataset_to_index": index + T,
           "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
           "ulap/task": e.task, "ulap/success": bool(e.success),
           "ulap/metadata": json.dumps(meta, sort_keys=True),
           "ulap/initial_state": np.asarray(ep["initial_state"], np.float64).tolist(),
           "ulap/final_state": np.asarray(ep["states"][T], np.float32).tolist() if len(ep["states"]) > T else None,
           "ulap/frame_steps": steps,
           "ulap/chunks": json.dumps([{"decision": int(d), "step": int(s), "source": src, "chunk": c.tolist()}
                                      for d, (s, src, c) in enumerate(zip(ep["chunk_steps"], ep["chunk_sources"],
                                                                          ep["chunks"]))], sort_keys=True),
           "ulap/row": json.dumps(e.row, sort_keys=True) if e.row is not None else None,
           "ulap/initial_record": json.dumps(e.record, sort_keys=True) if e.record is not None else None}
    if use_video:
        for k in CAMERAS:
            row[f"videos/{k}/chunk_index"] = 0
            row[f"videos/{k}/file_index"] = 0
            row[f"videos/{k}/from_timestamp"] = index / fps
            row[f"videos/{k}/to_timestamp"] = (index + T) / fps
    lo, hi = index, index + T
    for k in (STATE, ACTION):
        for stat, v in _stats(np.asarray(cols[k][lo:hi])).items():
            row[f"stats/{k}/{stat}"] = v
    row.update(e.extra)
    return row


def _features(size, out: Path, fps: int, ffmpeg: str | None, video_frames: dict) -> tuple[dict, dict]:
    """info.json's features, and per camera the video's info after encoding it (ffmpeg given)."""
    h, w = size
    use_video = ffmpeg is not None
    features = {
        STATE: {"dtype": "float32", "shape": [STATE_DIM], "names": STATE_NAMES},
        ACTION: {"dtype": "float32", "shape": [ACTION_DIM], "names": ACTION_NAMES},
    }
    video_info = {}
    if use_video:
        for k in CAMERAS:
            frames = (np.asarray(Image.open(io.BytesIO(encs[i])).convert("RGB")) for encs, i in video_frames[k])
            codec = encode_video(frames, out / VIDEO_PATH.format(video_key=k, chunk_index=0, file_index=0), fps,
                                 size, ffmpeg)
            video_info[k] = {"video.height": h, "video.width": w, "video.codec": codec, "video.pix_fmt": "yuv420p",
                             "video.is_depth_map": False, "video.fps": fps, "video.channels": 3, "has_audio": False}
    for k in CAMERAS:
        features[k] = {"dtype": "video" if use_video else "image", "shape": [h, w, 3],
                       "names": ["height", "width", "channels"]}
        if use_video:
            features[k]["info"] = video_info[k]
    features[SOURCE] = {"dtype": "string", "shape": [1], "names": None}
    features[SUCCESS] = {"dtype": "bool", "shape": [1], "names": None}
    features[DONE] = {"dtype": "bool", "shape": [1], "names": None}
    features[RECORDED] = {"dtype": "bool", "shape": [1], "names": None}
    for k, dt in DEFAULT_KEYS.items():
        features[k] = {"dtype": dt, "shape": [1], "names": None}
    return features, video_info


def _data_table(features: dict, cols: dict) -> pa.Table:
    """The data parquet: one column per non-video feature, typed as `features` says."""
    arrays, names = [], []
    for k, ft in features.items():
        if ft["dtype"] == "video":
            continue
        if ft["dtype"] == "image":
            arr = _struct_images(cols[k])
        elif ft["shape"] != [1]:
            flat = pa.array(np.asarray(cols[k], np.float32).ravel(), pa.float32())
            arr = pa.FixedSizeListArray.from_arrays(flat, ft["shape"][0])
        else:
            arr = pa.array(cols[k], {"string": pa.string(), "bool": pa.bool_()}.get(ft["dtype"]) or
                           pa.from_numpy_dtype(np.dtype(ft["dtype"])))
        arrays.append(arr)
        names.append(k)
    return pa.Table.from_arrays(arrays, names=names)


def _dataset_stats(cols: dict, episodes: list[ExportEpisode]) -> dict:
    """meta/stats.json: every numeric feature over all frames, the cameras over the recorded frames
    (the repeats add nothing)."""
    stats = {}
    for k in (STATE, ACTION):
        stats[k] = _stats(np.asarray(cols[k]))
    for k in (SUCCESS, DONE, RECORDED, *DEFAULT_KEYS):
        stats[k] = _stats(np.asarray(cols[k], np.float64))
    for k, cam in CAMERAS.items():
        imgs = np.stack([np.asarray(Image.open(io.BytesIO(b)).convert("RGB"))
                         for e in episodes for b in e.episode[cam + "_encoded"]])
        stats[k] = _image_stats(imgs)
    return stats


def _write_tasks(path: Path, tasks: dict[str, int]) -> None:
    """meta/tasks.parquet as pandas writes `DataFrame({"task_index": ...}, index=texts)`: the index is
    stored as column `__index_level_0__` and named in the schema's pandas metadata."""
    table = pa.table({"task_index": pa.array(list(tasks.values()), pa.int64()),
                      "__index_level_0__": pa.array(list(tasks), pa.string())})
    pandas_meta = {"index_columns": ["__index_level_0__"],
                   "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode",
                                       "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
                   "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                                "numpy_type": "int64", "metadata": None},
                               {"name": None, "field_name": "__index_level_0__", "pandas_type": "unicode",
                                "numpy_type": "object", "metadata": None}],
                   "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.3"}
    table = table.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


# ---- reading ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class FeatureMap:
    """Which dataset features carry our views, state and actions (the manifest's [collect.lerobot])."""
    primary: str = PRIMARY
    wrist: str = WRIST
    state: str = STATE
    action: str = ACTION
    success: str | None = SUCCESS
    all_successful: bool = False
    initial_state: str | None = None      # a feature whose first frame is the flattened simulator state


@dataclass
class DatasetEpisode:
    index: int                      # episode_index
    task_text: str
    length: int
    states: np.ndarray              # float32 [T, 8]
    actions: np.ndarray             # float32 [T, 7]
    sources: str                    # per step; "V" where the dataset has no action.source
    success: bool
    frames: dict[str, list]         # view feature -> encoded bytes (images) or RGB arrays (video) per frame step
    frame_steps: list[int]
    ulap: dict                      # our exported per-episode columns (empty for other datasets)
    initial_state: list[float] | None


class LeRobotDataset:
    """A local LeRobot v3.0 dataset, read with pyarrow against the documented layout."""

    def __init__(self, root, fmap: FeatureMap = FeatureMap()):
        self.root, self.fmap = Path(root), fmap
        info_path = self.root / INFO_PATH
        if not info_path.is_file():
            raise DatasetError(f"{info_path}: not found (expected a LeRobot v3.0 dataset directory)")
        try:
            self.info = json.loads(info_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DatasetError(f"{info_path}: not JSON ({e})") from None
        version = str(self.info.get("codebase_version", ""))
        if not version.startswith("v3."):
            raise DatasetError(f"{info_path}: codebase_version {version!r}, expected {CODEBASE_VERSION} "
                               f"(convert older datasets with lerobot's convert_dataset_v21_to_v30)")
        for key in ("fps", "features", "data_path"):
            if key not in self.info:
                raise DatasetError(f"{info_path}: missing field {key!r}")
        self.fps = int(self.info["fps"])
        self.features = self.info["features"]
        self._check_features(info_path)
        self.episodes = self._read_episodes()
        self.tasks = self._read_tasks()

    def _feature(self, name: str, role: str, where) -> dict:
        ft = self.features.get(name)
        if ft is None:
            raise DatasetError(f"{where}: feature {name!r} ({role}) is not in the dataset; it has "
                               f"{', '.join(sorted(self.features))}")
        return ft

    def _check_features(self, where) -> None:
        f = self.fmap
        for name, role, dim in ((f.state, "collect.lerobot.state", STATE_DIM),
                                (f.action, "collect.lerobot.action", ACTION_DIM)):
            ft = self._feature(name, role, where)
            if list(ft.get("shape", [])) != [dim]:
                raise DatasetError(f"{where}: feature {name!r} ({role}) has shape {list(ft.get('shape', []))}, "
                                   f"expected [{dim}]")
        for name, role in ((f.primary, "collect.lerobot.primary"), (f.wrist, "collect.lerobot.wrist")):
            ft = self._feature(name, role, where)
            shape = list(ft.get("shape", []))
            if ft.get("dtype") not in ("image", "video"):
                raise DatasetError(f"{where}: feature {name!r} ({role}) has dtype {ft.get('dtype')!r}, "
                                   f"expected image or video")
            if len(shape) != 3 or 3 not in (shape[0], shape[2]):
                raise DatasetError(f"{where}: feature {name!r} ({role}) has shape {shape}, expected [h, w, 3]")
        if not f.all_successful and (not f.success or f.success not in self.features):
            raise DatasetError(f"{where}: no success flag: feature {f.success!r} (collect.lerobot.success) is not "
                               f"in the dataset; set collect.lerobot.all_successful = true if every episode succeeded")
        if f.initial_state:
            self._feature(f.initial_state, "collect.lerobot.initial_state", where)

    def image_size(self, name: str) -> tuple[int, int]:
        shape = list(self.features[name]["shape"])
        return (shape[0], shape[1]) if shape[2] == 3 else (shape[1], shape[2])

    def _read_episodes(self) -> list[dict]:
        files = sorted((self.root / "meta" / "episodes").glob("*/*.parquet"))
        if not files:
            raise DatasetError(f"{self.root / 'meta' / 'episodes'}: no episode metadata parquet files")
        rows = []
        for p in files:
            try:
                rows += pq.read_table(p).to_pylist()
            except (pa.ArrowException, OSError) as e:
                raise DatasetError(f"{p}: unreadable parquet ({e})") from None
        for r in rows:
            for k in ("episode_index", "length"):
                if r.get(k) is None:
                    raise DatasetError(f"{files[0].parent}: episode {r.get('episode_index', '?')}: missing column {k!r}")
        return sorted(rows, key=lambda r: r["episode_index"])

    def _read_tasks(self) -> dict[int, str]:
        path = self.root / TASKS_PATH
        if not path.is_file():
            raise DatasetError(f"{path}: not found")
        t = pq.read_table(path)
        meta = json.loads((t.schema.metadata or {}).get(b"pandas", b"{}"))
        text_col = next((c for c in meta.get("index_columns", []) if isinstance(c, str) and c in t.column_names),
                        "task" if "task" in t.column_names else None)
        if text_col is None or "task_index" not in t.column_names:
            raise DatasetError(f"{path}: expected a task_index column and the task text as its index")
        return dict(zip(t.column("task_index").to_pylist(), t.column(text_col).to_pylist()))

    def _data_files(self) -> dict[tuple[int, int], list[dict]]:
        by_file: dict[tuple[int, int], list[dict]] = {}
        for r in self.episodes:
            key = (int(r.get("data/chunk_index") or 0), int(r.get("data/file_index") or 0))
            by_file.setdefault(key, []).append(r)
        return by_file

    def iter_episodes(self, frame_steps, select=lambda row, text: True):
        """Yield DatasetEpisode in episode_index order. frame_steps(row, length) -> the steps whose
        camera frames are kept; select(row, task_text) -> import this episode?"""
        f = self.fmap
        views = (f.primary, f.wrist)
        columns = [f.state, f.action, "frame_index", "episode_index"]
        if not f.all_successful:
            columns.append(f.success)
        if f.initial_state:
            columns.append(f.initial_state)
        if SOURCE in self.features:
            columns.append(SOURCE)
        image_views = [v for v in views if self.features[v]["dtype"] == "image"]
        video_views = [v for v in views if self.features[v]["dtype"] == "video"]
        columns += image_views
        wanted = []
        for (chunk, file), metas in sorted(self._data_files().items()):
            metas = [m for m in metas if select(m, self.task_text(m))]
            if not metas:
                continue
            path = self.root / self.info["data_path"].format(chunk_index=chunk, file_index=file)
            table = self._read_data(path, columns, metas)
            for m in metas:
                wanted.append((m, table))
        videos = self._decode_videos([m for m, _ in wanted], video_views, frame_steps) if video_views else {}
        for m, table in wanted:
            yield self._episode(m, table, views, image_views, video_views, videos, frame_steps)

    def task_text(self, m: dict) -> str:
        t = m.get("tasks")
        if isinstance(t, list) and t:
            return str(t[0])
        return str(t) if t else ""

    def _read_data(self, path: Path, columns: list[str], metas: list[dict]) -> dict:
        if not path.is_file():
            raise DatasetError(f"{path}: data file of episode {metas[0]['episode_index']} not found")
        try:
            schema = pq.read_schema(path)
        except (pa.ArrowException, OSError) as e:
            raise DatasetError(f"{path}: unreadable parquet ({e})") from None
        for c in columns:
            if c not in schema.names:
                raise DatasetError(f"{path}: column {c!r} (a feature in meta/info.json) is missing")
        ids = [m["episode_index"] for m in metas]
        table = pq.read_table(path, columns=columns, filters=[("episode_index", "in", ids)])
        ep = table.column("episode_index").to_numpy()
        return {"table": table, "episode": ep, "path": path}

    def _decode_videos(self, metas, video_views, frame_steps) -> dict:
        ffmpeg = find_ffmpeg()
        if ffmpeg is None:
            raise DatasetError(f"{self.root}: features {', '.join(video_views)} are videos and no ffmpeg executable "
                               f"was found (set ULAP_FFMPEG, put ffmpeg on PATH, or install imageio-ffmpeg)")
        out = {}
        for v in video_views:
            by_file: dict[tuple[int, int], list] = {}
            for m in metas:
                for k in ("chunk_index", "file_index", "from_timestamp"):
                    if m.get(f"videos/{v}/{k}") is None:
                        raise DatasetError(f"{self.root / 'meta/episodes'}: episode {m['episode_index']}: missing "
                                           f"column 'videos/{v}/{k}'")
                by_file.setdefault((int(m[f"videos/{v}/chunk_index"]), int(m[f"videos/{v}/file_index"])), []).append(m)
            for (chunk, file), ms in by_file.items():
                path = self.root / str(self.info.get("video_path") or VIDEO_PATH).format(
                    video_key=v, chunk_index=chunk, file_index=file)
                if not path.is_file():
                    raise DatasetError(f"{path}: video of {v} for episode {ms[0]['episode_index']} not found")
                need = {}
                for m in ms:
                    start = round(float(m[f"videos/{v}/from_timestamp"]) * self.fps)
                    for s in frame_steps(m, int(m["length"])):
                        need[start + s] = (m["episode_index"], s)
                frames, total = decode_video_frames(path, self.image_size(v), set(need), ffmpeg)
                for n, (e, s) in need.items():
                    if n not in frames:
                        raise DatasetError(f"{path}: episode {e}: feature {v!r}: frame {s} is missing "
                                           f"(the video has {total} frames; missing frames)")
                    out[(v, e, s)] = frames[n]
        return out

    def _episode(self, m, data, views, image_views, video_views, videos, frame_steps) -> DatasetEpisode:
        f, e, T = self.fmap, int(m["episode_index"]), int(m["length"])
        where = f"{data['path']}: episode {e}"
        rows = np.nonzero(data["episode"] == e)[0]
        sub = data["table"].take(pa.array(rows))
        idx = sub.column("frame_index").to_numpy()
        order = np.argsort(idx, kind="stable")
        idx = idx[order]
        if len(idx) != T or not np.array_equal(idx, np.arange(T)):
            have = set(idx.tolist())
            gaps = [i for i in range(T) if i not in have][:5]
            raise DatasetError(f"{where}: frame_index has {len(idx)} rows for length {T}"
                               + (f", missing frames {gaps}" if gaps else " (duplicate or out-of-range frames)"))
        sub = sub.take(pa.array(order))

        def vectors(name, dim):
            col = sub.column(name).to_pylist()
            bad = next((i for i, v in enumerate(col) if v is None or len(v) != dim), None)
            if bad is not None:
                got = "null" if col[bad] is None else f"{len(col[bad])} values"
                raise DatasetError(f"{where}: feature {name!r}: frame {bad} has {got}, expected {dim}")
            return np.asarray(col, np.float32).reshape(T, dim)

        states, actions = vectors(f.state, STATE_DIM), vectors(f.action, ACTION_DIM)
        if f.all_successful:
            success = True
        else:
            flags = sub.column(f.success).to_pylist()
            if all(x is None for x in flags):
                raise DatasetError(f"{where}: feature {f.success!r} (success flag) is null in every frame")
            success = any(bool(x) for x in flags if x is not None)
        sources = "".join(str(s or "V") for s in sub.column(SOURCE).to_pylist()) if SOURCE in sub.column_names \
            else "V" * T
        steps = list(frame_steps(m, T))
        frames = {}
        for v in views:
            if v in image_views:
                col = sub.column(v).to_pylist()
                out = []
                for s in steps:
                    cell = col[s] if s < T else None
                    data_b = (cell or {}).get("bytes") if isinstance(cell, dict) else None
                    if data_b is None and isinstance(cell, dict) and cell.get("path"):
                        p = self.root / cell["path"]
                        data_b = p.read_bytes() if p.is_file() else None
                    if data_b is None:
                        raise DatasetError(f"{where}: feature {v!r}: frame {s} has no image (missing frames)")
                    try:
                        im = Image.open(io.BytesIO(data_b))
                        dims = (im.size[1], im.size[0], len(im.getbands()))
                    except (OSError, ValueError, SyntaxError) as exc:   # PIL's errors for undecodable bytes
                        raise DatasetError(f"{where}: feature {v!r}: frame {s} is not a readable image ({exc})") from None
                    if dims != (*self.image_size(v), 3):
                        raise DatasetError(f"{where}: feature {v!r}: frame {s} is {dims[0]}x{dims[1]}x{dims[2]}, "
                                           f"expected {self.image_size(v)[0]}x{self.image_size(v)[1]}x3 (meta/info.json)")
                    out.append(data_b)
                frames[v] = out
            else:
                frames[v] = [videos[(v, e, s)] for s in steps]
        ulap = {k.removeprefix("ulap/"): val for k, val in m.items() if k.startswith("ulap/")}
        init = None
        if f.initial_state:
            first = sub.column(f.initial_state).to_pylist()[0]
            init = None if first is None else [float(x) for x in np.ravel(first)]
        elif ulap.get("initial_state"):
            init = [float(x) for x in ulap["initial_state"]]
        return DatasetEpisode(index=e, task_text=self.task_text(m), length=T, states=states, actions=actions,
                              sources=sources, success=success, frames=frames, frame_steps=steps, ulap=ulap,
                              initial_state=init)
