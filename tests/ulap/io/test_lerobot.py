"""LeRobot v3.0 datasets: `ulap export lerobot` out, `collect.source = "lerobot:PATH"` in.

The layout is checked with pyarrow against the v3.0 format (ulap/io/lerobot.py cites its source), and
with the real `lerobot` LeRobotDataset where a separate virtual environment has it
(ULAP_LEROBOT_PYTHON, default /tmp/lerobot-venv/bin/python; see README "LeRobot datasets")."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from ulap.io.episodes import episode_bytes, read_episode
from ulap.io.lerobot import DatasetError, find_ffmpeg
from ulap.io.observation import IMAGE, WRIST_IMAGE
from ulap.io.tables import COLLECT_EPISODES
from ulap.jobs.lerobot_import import import_dataset

REPO = Path(__file__).resolve().parents[3]
LEROBOT_PYTHON = Path(os.environ.get("ULAP_LEROBOT_PYTHON", "/tmp/lerobot-venv/bin/python"))
SIZE, STRIDE, H = 32, 4, 16
BENCH = {"tasks": ["lift"], "camera_size": SIZE, "chunk_length": H, "stride": STRIDE, "exec_horizon": {}}
MAPPING = {"primary": "observation.images.front", "wrist": "observation.images.wrist", "state": "observation.state",
           "action": "action", "success": "next.success", "all_successful": False, "initial_state": None,
           "task": None}


def cli(*args, env=None, check=True):
    env = dict(os.environ, **(env or {}))
    env["PYTHONPATH"] = str(REPO)
    proc = subprocess.run([sys.executable, "-m", "stages.cli", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=900, check=False)
    if check and proc.returncode != 0:
        raise AssertionError(proc.stderr)
    return proc


def synthetic_episode(index: int, T: int, success: bool, sources: str | None = None, seed: int = 0) -> dict:
    """An episode record as the rollout writes it (no simulator): frames every STRIDE steps."""
    rng = np.random.default_rng(seed + index)
    img = lambda: rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    actions = rng.uniform(-1, 1, (T, 7)).astype(np.float32)
    return {"initial_state": rng.normal(size=12), "actions": actions, "sources": sources or "V" * T,
            "states": rng.normal(size=(T + 1, 8)).astype(np.float32),
            "frames": [{"step": s, IMAGE: img(), WRIST_IMAGE: img()} for s in range(0, T, STRIDE)],
            "chunks": [{"decision": d, "step": s, "source": (sources or "V" * T)[s], "chunk": actions[s:s + 4]}
                       for d, s in enumerate(range(0, T, 4))],
            "success": success, "steps": T, "decisions": len(range(0, T, 4)), "schedule": "V" * len(range(0, T, 4)),
            "vla_calls": len(range(0, T, 4)), "local_calls": 0,
            "metadata": {"task": "lift", "split": "train", "init_id": f"lift/train/{index:04d}", "seed": 100 + index,
                         "policy": "teacher", "chunk_length": H, "exec_horizon": H, "stride": STRIDE,
                         "instruction": "pick up the red cube", "camera_size": SIZE}}


def synthetic_collect(root: Path, lengths=(9, 12, 7), successes=(True, True, False)) -> Path:
    """A collect-artifact layout (episodes.csv, episodes/lift/*.mcap, initial_states.json)."""
    rows, records = [], []
    for i, (T, ok) in enumerate(zip(lengths, successes)):
        ep = synthetic_episode(i, T, ok)
        f = f"episodes/lift/{i:04d}.mcap"
        (root / f).parent.mkdir(parents=True, exist_ok=True)
        (root / f).write_bytes(episode_bytes(ep, image_format="jpeg"))
        rows.append({"task": "lift", "split": "train", "init_id": f"lift/train/{i:04d}", "index": i, "seed": 100 + i,
                     "success": int(ok), "steps": T, "decisions": ep["decisions"], "policy_calls": ep["decisions"],
                     "frames": len(ep["frames"]), "infra_retries": 0, "file": f})
        records.append({"id": f"lift/train/{i:04d}", "task": "lift", "split": "train", "index": i, "seed": 100 + i,
                        "base_seed": 1000, "state": ep["initial_state"].tolist(), "model_sha256": "x" * 64})
    COLLECT_EPISODES.write(root / "episodes.csv", rows)
    (root / "initial_states.json").write_text(json.dumps(records, sort_keys=True) + "\n")
    return root


@pytest.fixture
def dataset(tmp_path) -> Path:
    art = synthetic_collect(tmp_path / "collect")
    cli("export", "lerobot", str(art), "--out", str(tmp_path / "ds"), "--media", "images")
    return tmp_path / "ds"


# ---- export: the v3.0 layout -----------------------------------------------------------------------

def test_export_layout_matches_v30_schema(dataset):
    info = json.loads((dataset / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 20
    assert info["total_episodes"] == 3 and info["total_frames"] == 9 + 12 + 7 and info["total_tasks"] == 1
    assert info["splits"] == {"train": "0:3"} and info["video_path"] is None
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    feats = info["features"]
    assert feats["observation.state"] == {"dtype": "float32", "shape": [8], "names": feats["observation.state"]["names"]}
    assert feats["action"]["shape"] == [7] and feats["observation.images.front"]["dtype"] == "image"
    assert feats["observation.images.wrist"]["shape"] == [SIZE, SIZE, 3]
    for k in ("timestamp", "frame_index", "episode_index", "index", "task_index", "action.source", "next.success"):
        assert feats[k]["shape"] == [1], k
    data = pq.read_table(dataset / "data/chunk-000/file-000.parquet")
    assert set(data.column_names) == set(feats)          # every column is a declared feature (none is a video)
    assert data.schema.field("observation.state").type == pa.list_(pa.float32(), 8)
    assert data.schema.field("observation.images.front").type == pa.struct([("bytes", pa.binary()), ("path", pa.string())])
    assert data.column("index").to_pylist() == list(range(28))
    assert data.column("frame_index").to_pylist()[:10] == list(range(9)) + [0]
    assert np.allclose(data.column("timestamp").to_numpy()[:9], np.arange(9) / 20)
    succ = data.column("next.success").to_pylist()
    assert succ[8] and succ[20] and sum(succ) == 2        # last frame of the two successful episodes
    eps = pq.read_table(dataset / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(e["episode_index"], e["length"], e["dataset_from_index"], e["dataset_to_index"]) for e in eps] == \
        [(0, 9, 0, 9), (1, 12, 9, 21), (2, 7, 21, 28)]
    assert all(e["tasks"] == ["pick up the red cube"] and e["data/chunk_index"] == 0 for e in eps)
    assert "stats/observation.state/mean" in eps[0]
    tasks = pq.read_table(dataset / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["__index_level_0__"]
    assert tasks.column("__index_level_0__").to_pylist() == ["pick up the red cube"]
    stats = json.loads((dataset / "meta/stats.json").read_text())
    assert set(stats["action"]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}
    assert np.asarray(stats["observation.images.front"]["mean"]).shape == (3, 1, 1)
    # recorded frames carry the episode file's bytes; steps in between repeat the last recorded frame
    ep0 = read_episode(dataset.parent / "collect/episodes/lift/0000.mcap", images=False, encoded=True)
    col = data.column("observation.images.front").to_pylist()
    assert col[0]["bytes"] == ep0[IMAGE + "_encoded"][0] and col[3]["bytes"] == col[0]["bytes"]
    assert col[4]["bytes"] == ep0[IMAGE + "_encoded"][1]
    assert data.column("ulap.frame_recorded").to_pylist()[:5] == [True, False, False, False, True]


def test_export_evaluate_recordings_carry_action_sources(tmp_path):
    art = tmp_path / "evaluate"
    srcs = "VVVVLLLLHHVV"
    ep = synthetic_episode(0, len(srcs), True, sources=srcs)
    ep["metadata"]["condition"] = "single_rho0.5"
    (art / "recordings/single_rho0.5").mkdir(parents=True)
    (art / "recordings/single_rho0.5/lift_eval_0000.mcap").write_bytes(episode_bytes(ep, image_format="jpeg"))
    (art / "manifest.json").write_text(json.dumps({"stage": "evaluate"}))
    out = cli("export", "lerobot", str(art), "--out", str(tmp_path / "ds"), "--media", "images")
    assert "1 episodes" in out.stdout and "evaluate artifact" in out.stdout
    data = pq.read_table(tmp_path / "ds/data/chunk-000/file-000.parquet")
    assert "".join(data.column("action.source").to_pylist()) == srcs
    eps = pq.read_table(tmp_path / "ds/meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert eps[0]["ulap/condition"] == "single_rho0.5"


def test_export_refuses_other_artifacts_and_nonempty_output(tmp_path, dataset):
    (tmp_path / "train").mkdir()
    (tmp_path / "train/manifest.json").write_text(json.dumps({"stage": "train"}))
    proc = cli("export", "lerobot", str(tmp_path / "train"), "--out", str(tmp_path / "o"), check=False)
    assert proc.returncode == 2 and "'train' artifact" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    proc = cli("export", "lerobot", str(tmp_path / "collect"), "--out", str(dataset), check=False)
    assert proc.returncode == 2 and "not empty" in proc.stderr


# ---- import: our exports come back exactly ---------------------------------------------------------

def test_import_restores_episode_files_exactly(dataset, tmp_path):
    results, summary = import_dataset(dataset, MAPPING, BENCH, "jpeg")
    assert summary["episodes"] == {"lift": 3} and summary["successes"] == {"lift": 2}
    assert [r["row"]["init_id"] for r in results] == ["lift/train/0000", "lift/train/0001"]
    rows = {r["init_id"]: r for r in COLLECT_EPISODES.read(tmp_path / "collect/episodes.csv")}
    records = {r["id"]: r for r in json.loads((tmp_path / "collect/initial_states.json").read_text())}
    for res in results:
        orig = rows[res["row"]["init_id"]]
        assert res["mcap"] == (tmp_path / "collect" / orig["file"]).read_bytes()
        assert res["row"] == {k: orig[k] for k in COLLECT_EPISODES.names if k != "file"}
        assert res["record"] == records[orig["init_id"]]


def test_import_foreign_dataset(dataset):
    """A dataset without our ulap/* columns: frames every stride steps, task from its text, no sim state."""
    ep_path = dataset / "meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(ep_path)
    pq.write_table(t.select([c for c in t.column_names if not c.startswith("ulap/")]), ep_path)
    data_path = dataset / "data/chunk-000/file-000.parquet"
    d = pq.read_table(data_path)
    pq.write_table(d.drop_columns(["action.source"]), data_path)
    info = json.loads((dataset / "meta/info.json").read_text())
    del info["features"]["action.source"]
    (dataset / "meta/info.json").write_text(json.dumps(info))
    results, summary = import_dataset(dataset, MAPPING, BENCH, "jpeg")
    assert summary["successes"] == {"lift": 2} and len(results) == 2
    ep = read_episode_bytes(results[1]["mcap"], dataset.parent)
    assert ep["metadata"]["split"] == "lerobot" and ep["metadata"]["init_id"] == "lift/lerobot/0001"
    assert ep["frame_steps"].tolist() == [0, 4, 8] and ep["sources"] == "V" * 12 and len(ep["states"]) == 12
    assert results[1]["record"]["state"] is None
    orig = read_episode(dataset.parent / "collect/episodes/lift/0001.mcap")
    assert np.array_equal(ep[IMAGE], orig[IMAGE]) and np.array_equal(ep["actions"], orig["actions"])
    # all_successful: no flag needed, every episode imported
    results, _ = import_dataset(dataset, dict(MAPPING, all_successful=True, success="nope"), BENCH, "jpeg")
    assert len(results) == 3


def test_import_maps_initial_state_feature_and_task(dataset):
    """collect.lerobot.initial_state: the first frame of a feature is the episode's simulator state."""
    ep_path = dataset / "meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(ep_path)
    pq.write_table(t.select([c for c in t.column_names if not c.startswith("ulap/")])
                   .set_column(t.column_names.index("tasks"), "tasks", pa.array([["some other text"]] * 3)), ep_path)
    sim = np.arange(28 * 5, dtype=np.float64).reshape(28, 5)
    _edit_data(dataset, lambda d: d.append_column("observation.sim_state", pa.array(sim.tolist(), pa.list_(pa.float64(), 5))))
    _edit_info(dataset, lambda i: i["features"].update({"observation.sim_state": {"dtype": "float64", "shape": [5],
                                                                                  "names": None}}))
    results, _ = import_dataset(dataset, dict(MAPPING, initial_state="observation.sim_state", task="lift"), BENCH, "jpeg")
    assert [r["record"]["state"] for r in results] == [sim[0].tolist(), sim[9].tolist()]
    ep = read_episode_bytes(results[1]["mcap"], dataset.parent)
    assert ep["initial_state"].tolist() == sim[9].tolist() and ep["metadata"]["instruction"] == "some other text"
    msg = _error(dataset, dict(MAPPING, initial_state="observation.nope", task="lift"))
    assert "'observation.nope'" in msg and "collect.lerobot.initial_state" in msg


def test_import_skips_episodes_of_other_tasks(dataset):
    ep_path = dataset / "meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(ep_path)
    i = t.column_names.index("ulap/task")
    pq.write_table(t.set_column(i, "ulap/task", pa.array(["lift", "lift_moving", "lift"])), ep_path)
    _edit_data(dataset, lambda d: d.filter(pa.compute.not_equal(d.column("index"), 12)))  # episode 1: never read
    results, summary = import_dataset(dataset, MAPPING, BENCH, "jpeg")
    assert summary["other_tasks"] == 1 and summary["episodes"] == {"lift": 2} and summary["successes"] == {"lift": 1}
    assert [r["row"]["init_id"] for r in results] == ["lift/train/0000"]


def read_episode_bytes(data: bytes, tmp: Path) -> dict:
    p = tmp / "probe.mcap"
    p.write_bytes(data)
    return read_episode(p)


# ---- malformed datasets: one line naming the file/episode, the feature and what was expected -------

def _edit_info(ds: Path, fn):
    info = json.loads((ds / "meta/info.json").read_text())
    fn(info)
    (ds / "meta/info.json").write_text(json.dumps(info))


def _edit_data(ds: Path, fn):
    path = ds / "data/chunk-000/file-000.parquet"
    pq.write_table(fn(pq.read_table(path)), path)


def _error(ds: Path, mapping=MAPPING, bench=BENCH) -> str:
    with pytest.raises(DatasetError) as exc:
        import_dataset(ds, mapping, bench, "jpeg")
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


def test_malformed_missing_feature(dataset):
    _edit_info(dataset, lambda i: i["features"].pop("observation.images.wrist"))
    msg = _error(dataset)
    assert "meta/info.json" in msg and "'observation.images.wrist'" in msg and "collect.lerobot.wrist" in msg


def test_malformed_missing_column(dataset):
    _edit_data(dataset, lambda t: t.drop_columns(["action"]))
    msg = _error(dataset)
    assert "file-000.parquet" in msg and "column 'action'" in msg


def test_malformed_wrong_shape(dataset):
    _edit_info(dataset, lambda i: i["features"]["observation.state"].update(shape=[9]))
    msg = _error(dataset)
    assert "'observation.state'" in msg and "shape [9]" in msg and "expected [8]" in msg
    _edit_info(dataset, lambda i: i["features"]["observation.state"].update(shape=[8]))
    msg = _error(dataset, bench=dict(BENCH, camera_size=64))
    assert "'observation.images.front'" in msg and "expected 64x64 (benchmark.camera_size)" in msg


def test_malformed_wrong_vector_length_in_a_frame(dataset):
    def shorten(t):
        col = t.column("action").to_pylist()
        col[3] = col[3][:5]
        i = t.column_names.index("action")
        return t.set_column(i, "action", pa.array(col, pa.list_(pa.float32())))
    _edit_data(dataset, shorten)
    msg = _error(dataset)
    assert "episode 0" in msg and "'action'" in msg and "frame 3 has 5 values, expected 7" in msg


def test_malformed_missing_frames(dataset):
    _edit_data(dataset, lambda t: t.filter(pa.compute.not_equal(t.column("index"), 14)))   # episode 1, frame 5
    msg = _error(dataset)
    assert "episode 1" in msg and "missing frames [5]" in msg


def test_malformed_missing_image(dataset):
    def drop_image(t):
        col = t.column("observation.images.front").to_pylist()
        col[9 + 4] = None                                    # episode 1, frame 4 (a recorded frame)
        i = t.column_names.index("observation.images.front")
        return t.set_column(i, "observation.images.front", pa.array(col, t.schema.field(i).type))
    _edit_data(dataset, drop_image)
    msg = _error(dataset)
    assert "episode 1" in msg and "'observation.images.front'" in msg and "frame 4 has no image" in msg


def test_malformed_no_success_flag(dataset):
    _edit_info(dataset, lambda i: i["features"].pop("next.success"))
    msg = _error(dataset)
    assert "no success flag" in msg and "'next.success'" in msg and "all_successful = true" in msg


def test_malformed_null_success_flags(dataset):
    def nulls(t):
        i = t.column_names.index("next.success")
        col = t.column(i).to_pylist()
        col[:9] = [None] * 9
        return t.set_column(i, "next.success", pa.array(col, pa.bool_()))
    _edit_data(dataset, nulls)
    msg = _error(dataset)
    assert "episode 0" in msg and "'next.success'" in msg and "null in every frame" in msg


def test_malformed_version_and_task(dataset):
    _edit_info(dataset, lambda i: i.update(codebase_version="v2.1"))
    assert "codebase_version 'v2.1', expected v3.0" in _error(dataset)
    _edit_info(dataset, lambda i: i.update(codebase_version="v3.0"))
    ep_path = dataset / "meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(ep_path)
    pq.write_table(t.drop_columns(["ulap/task"]).set_column(t.column_names.index("tasks"), "tasks",
                   pa.array([["stack the blocks"]] * 3)), ep_path)
    msg = _error(dataset)
    assert "episode 0" in msg and "'stack the blocks'" in msg and "collect.lerobot.task" in msg


# ---- the manifest ----------------------------------------------------------------------------------

def test_manifest_source_fills_the_data_path():
    from stages.config import Collect
    assert Collect().source == "simulator" and Collect().lerobot is None
    c = Collect(source="lerobot:/data/ds", lerobot={"wrist": "observation.images.hand"})
    assert c.lerobot.path == "/data/ds" and c.lerobot.wrist == "observation.images.hand"
    assert Collect(source="lerobot:rel/ds").lerobot.path == "rel/ds"
    for bad, why in (({"source": "hub:x"}, "expected 'simulator' or 'lerobot:PATH'"),
                     ({"lerobot": {"all_successful": True}}, "collect.source is 'simulator'"),
                     ({"source": "lerobot:a", "lerobot": {"path": "b"}}, "differs"),
                     ({"source": "lerobot:a", "lerobot": {"task": "lfit"}}, "lift")):
        with pytest.raises(ValueError, match=why):
            Collect(**bad)


def test_dataset_content_enters_collect_key(dataset, tmp_path):
    from pipeline.engine import Engine
    from stages.app import build_app
    man = tmp_path / "m.toml"
    man.write_text(f'[experiment]\nname = "m"\n[benchmark]\ntasks = ["lift"]\ncamera_size = {SIZE}\n'
                   f'[collect]\nsource = "lerobot:{dataset}"\nmin_success_rate = 0.5\n[evaluate]\ntasks = ["lift"]\n')
    os.environ["ULAP_ARTIFACTS"] = str(tmp_path / "store")
    try:
        def key():
            app = build_app()
            engine = Engine(app, app.load_manifest(str(man)))
            engine.run(["base"])    # collect keys on the (disabled, one-file) base artifact
            return engine.resolve("collect").key
        k1 = key()
        assert k1 is not None
        _edit_info(dataset, lambda i: i.update(robot_type="panda2"))
        assert key() != k1
    finally:
        del os.environ["ULAP_ARTIFACTS"]


# ---- video and the real LeRobot reader -------------------------------------------------------------

def _ffmpeg() -> str | None:
    exe = find_ffmpeg()
    if exe is None and LEROBOT_PYTHON.is_file():   # imageio-ffmpeg's binary inside the lerobot venv
        found = sorted(LEROBOT_PYTHON.parents[1].glob("lib/python3*/site-packages/imageio_ffmpeg/binaries/ffmpeg-*"))
        exe = str(found[0]) if found else None
    return exe


def test_video_export_and_import(tmp_path):
    exe = _ffmpeg()
    if exe is None:
        pytest.skip("no ffmpeg executable (ULAP_FFMPEG, PATH, imageio-ffmpeg): cameras export as images only")
    art = synthetic_collect(tmp_path / "collect")
    env = {"ULAP_FFMPEG": exe}
    cli("export", "lerobot", str(art), "--out", str(tmp_path / "ds"), "--media", "video", env=env)
    info = json.loads((tmp_path / "ds/meta/info.json").read_text())
    assert info["features"]["observation.images.front"]["dtype"] == "video"
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    assert (tmp_path / "ds/videos/observation.images.front/chunk-000/file-000.mp4").is_file()
    data = pq.read_table(tmp_path / "ds/data/chunk-000/file-000.parquet")
    assert "observation.images.front" not in data.column_names
    eps = pq.read_table(tmp_path / "ds/meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert eps[1]["videos/observation.images.front/from_timestamp"] == pytest.approx(9 / 20)
    os.environ["ULAP_FFMPEG"] = exe
    try:
        results, _ = import_dataset(tmp_path / "ds", MAPPING, BENCH, "png")
    finally:
        del os.environ["ULAP_FFMPEG"]
    ep = read_episode_bytes(results[1]["mcap"], tmp_path)
    orig = read_episode(art / "episodes/lift/0001.mcap")
    assert ep[IMAGE].shape == orig[IMAGE].shape and ep["metadata"]["image_format"] == "png"
    # lossy (yuv420p): decoded frames are near, not equal, to the originals
    assert np.abs(ep[IMAGE].astype(int) - orig[IMAGE].astype(int)).mean() < 60


LEROBOT_CHECK = r"""
import json, sys
import numpy as np
from lerobot.datasets.lerobot_dataset import LeRobotDataset
ds = LeRobotDataset("local/ulap-export", root=sys.argv[1], video_backend="pyav")
out = {"len": len(ds), "episodes": ds.num_episodes, "fps": ds.fps, "cameras": ds.meta.camera_keys, "frames": []}
try:
    ds[0]
except AttributeError as e:   # lerobot 0.4's pyav path needs torchvision.io.VideoReader (gone in 0.28)
    out["no_video_decoder"] = str(e)
    out["state0"] = ds.hf_dataset[0]["observation.state"].tolist()
    print(json.dumps(out))
    sys.exit(0)
for i in (0, 3, 4, 9, len(ds) - 1):
    it = ds[i]
    out["frames"].append({"task": it["task"], "episode": int(it["episode_index"]), "frame": int(it["frame_index"]),
                          "state": it["observation.state"].tolist(), "action": it["action"].tolist(),
                          "source": it["action.source"], "success": bool(it["next.success"]),
                          "front": (it["observation.images.front"].numpy() * 255).round().astype(int).tolist()})
print(json.dumps(out))
"""


@pytest.mark.parametrize("media", ["images", "video"])
def test_real_lerobot_reader_opens_export(tmp_path, media):
    if not LEROBOT_PYTHON.is_file():
        pytest.skip(f"no lerobot virtual environment at {LEROBOT_PYTHON} (ULAP_LEROBOT_PYTHON; README: LeRobot datasets)")
    probe = subprocess.run([str(LEROBOT_PYTHON), "-c", "import lerobot.datasets.lerobot_dataset"], capture_output=True,
                           check=False)
    if probe.returncode != 0:
        pytest.skip(f"{LEROBOT_PYTHON} cannot import lerobot.datasets.lerobot_dataset")
    env = {}
    if media == "video":
        exe = _ffmpeg()
        if exe is None:
            pytest.skip("no ffmpeg executable for a video export")
        env = {"ULAP_FFMPEG": exe}
    art = synthetic_collect(tmp_path / "collect")
    cli("export", "lerobot", str(art), "--out", str(tmp_path / "ds"), "--media", media, env=env)
    proc = subprocess.run([str(LEROBOT_PYTHON), "-c", LEROBOT_CHECK, str(tmp_path / "ds")], capture_output=True,
                          text=True, timeout=600, env=dict(os.environ, HF_HUB_OFFLINE="1"), check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = json.loads(proc.stdout.strip().splitlines()[-1])
    assert got["len"] == 28 and got["episodes"] == 3 and got["fps"] == 20
    assert got["cameras"] == ["observation.images.front", "observation.images.wrist"]
    eps = [read_episode(art / f"episodes/lift/{i:04d}.mcap") for i in range(3)]
    if "no_video_decoder" in got:
        assert np.array_equal(np.float32(got["state0"]), eps[0]["states"][0])
        pytest.skip(f"LeRobotDataset opened the video export, but its video decoder is unavailable in "
                    f"{LEROBOT_PYTHON} ({got['no_video_decoder']})")
    starts = [0, 9, 21]
    for fr in got["frames"]:
        ep = eps[fr["episode"]]
        t = fr["frame"]
        assert starts[fr["episode"]] + t in (0, 3, 4, 9, 27)
        assert fr["task"] == "pick up the red cube" and fr["source"] == "V"
        assert np.array_equal(np.float32(fr["state"]), ep["states"][t])
        assert np.array_equal(np.float32(fr["action"]), ep["actions"][t])
        k = max(i for i, s in enumerate(ep["frame_steps"]) if s <= t)   # the last recorded frame
        img = np.asarray(fr["front"]).transpose(1, 2, 0)
        if media == "images":
            assert np.array_equal(img, ep[IMAGE][k])
        else:
            assert np.abs(img - ep[IMAGE][k].astype(int)).mean() < 60
    assert got["frames"][-1]["success"] is False and got["frames"][2]["success"] is False


# ---- the round trip through the pipeline -----------------------------------------------------------

TINY = """
[experiment]
name = "{name}"
[benchmark]
tasks = ["lift"]
camera_size = 64
[initial_states]
eval_count = 2
[collect]
attempts = 3
min_success_rate = 0.6
{source}
[train]
epochs = 2
warmup_epochs = 1
[evaluate]
tasks = ["lift"]
"""

KEY = ("from pipeline.engine import Engine; from stages.app import build_app; import sys; app = build_app(); "
       "print(Engine(app, app.load_manifest(sys.argv[1])).resolve(sys.argv[2]).key)")


def _files(root: Path, stage: str) -> dict[str, bytes]:
    (d,) = [p for p in (root / stage).iterdir() if p.is_dir()]
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in sorted(d.rglob("*"))
            if p.is_file() and p.name != "manifest.json"}


def _key(store: Path, manifest: Path, stage: str) -> str:
    env = dict(os.environ, ULAP_ARTIFACTS=str(store), PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-c", KEY, str(manifest), stage], cwd=REPO, env=env, capture_output=True,
                          text=True, check=True).stdout.strip()


@pytest.mark.slow
def test_round_trip_gives_identical_examples_and_train_key(tmp_path):
    sim = tmp_path / "sim.toml"
    sim.write_text(TINY.format(name="sim", source=""))
    env = {"ULAP_REPORTS": str(tmp_path / "reports")}
    cli("run", "encode", "--manifest", str(sim), "--workers", "1", env=dict(env, ULAP_ARTIFACTS=str(tmp_path / "a")))
    (col,) = [p for p in (tmp_path / "a/collect").iterdir() if p.is_dir()]
    cli("export", "lerobot", str(col), "--out", str(tmp_path / "ds"), "--media", "images")
    imp = tmp_path / "imp.toml"
    imp.write_text(TINY.format(name="imp", source=f'source = "lerobot:{tmp_path / "ds"}"'))
    cli("run", "encode", "--manifest", str(imp), "--workers", "1", env=dict(env, ULAP_ARTIFACTS=str(tmp_path / "b")))

    a, b = _files(tmp_path / "a", "collect"), _files(tmp_path / "b", "collect")
    ok = [r for r in COLLECT_EPISODES.read(col / "episodes.csv") if r["success"]]
    assert ok and sorted(k for k in b if k.endswith(".mcap")) == sorted(r["file"] for r in ok)
    for r in ok:                                        # the successful episodes' files, byte for byte
        assert b[r["file"]] == a[r["file"]]
    records = json.loads(a["initial_states.json"])
    assert json.loads(b["initial_states.json"]) == [x for x in records if x["id"] in {r["init_id"] for r in ok}]
    assert _files(tmp_path / "a", "encode") == _files(tmp_path / "b", "encode")   # features, byte for byte
    ka, kb = _key(tmp_path / "a", sim, "train"), _key(tmp_path / "b", imp, "train")
    assert ka and ka == kb                              # same trained-model key
    # and the train stage's examples, built from each encode artifact
    code = ("import sys, json, numpy as np; from ulap.jobs.train import examples_for; from ulap.io.tables import FEATURES;"
            "from pathlib import Path; d = Path(sys.argv[1]); rows = FEATURES.read(d / 'features.csv');"
            "ex = examples_for({'feature_dir': str(d), 'rows': rows, 'tasks': ['lift'], 'horizon': 16, 'stride': 4, "
            "'grid': 7}); import hashlib; h = hashlib.sha256();"
            "[h.update(np.ascontiguousarray(getattr(ex, k)).tobytes()) for k in sorted(vars(ex)) "
            " if isinstance(getattr(ex, k), np.ndarray)]; print(len(ex), h.hexdigest())")
    digests = []
    for store in ("a", "b"):
        (d,) = [p for p in (tmp_path / store / "encode").iterdir() if p.is_dir()]
        out = subprocess.run([sys.executable, "-c", code, str(d)], cwd=REPO, capture_output=True, text=True,
                             env=dict(os.environ, PYTHONPATH=str(REPO)), check=False)
        assert out.returncode == 0, out.stderr
        digests.append(out.stdout.strip())
    assert digests[0] == digests[1] and int(digests[0].split()[0]) > 0
    # the audit compared the dataset's initial states (restored from our export) with the eval set
    audit_a, audit_b = _files(tmp_path / "a", "audit"), _files(tmp_path / "b", "audit")
    assert audit_a["eval_states.json"] == audit_b["eval_states.json"]
    assert "skipped" not in json.loads(audit_b["audit.json"])


@pytest.mark.slow
def test_audit_skips_dataset_without_sim_state_and_says_why(dataset, tmp_path):
    ep_path = dataset / "meta/episodes/chunk-000/file-000.parquet"
    t = pq.read_table(ep_path)
    pq.write_table(t.select([c for c in t.column_names if not c.startswith("ulap/")]), ep_path)
    man = tmp_path / "m.toml"
    man.write_text(TINY.format(name="m", source=f'source = "lerobot:{dataset}"').replace("camera_size = 64",
                                                                                          f"camera_size = {SIZE}"))
    store = tmp_path / "store"
    cli("run", "audit", "--manifest", str(man), "--workers", "1",
        env={"ULAP_ARTIFACTS": str(store), "ULAP_REPORTS": str(tmp_path / "r")})
    (d,) = [p for p in (store / "audit").iterdir() if p.is_dir()]
    checks = {c["name"]: c for c in json.loads((d / "manifest.json").read_text())["checks"]}
    skip = checks["train/eval disjointness of dataset episodes"]
    assert skip["ok"] and "skipped for 2 train episode(s)" in skip["detail"] and "no initial simulator state" in skip["detail"]
    assert json.loads((d / "audit.json").read_text())["skipped"][0]["train_id"] == "lift/lerobot/0000"


@pytest.mark.slow
def test_malformed_dataset_fails_collect_in_one_line(dataset, tmp_path):
    _edit_info(dataset, lambda i: i["features"]["action"].update(shape=[6]))
    man = tmp_path / "m.toml"
    man.write_text(TINY.format(name="m", source=f'source = "lerobot:{dataset}"').replace("camera_size = 64",
                                                                                          f"camera_size = {SIZE}"))
    proc = cli("run", "collect", "--manifest", str(man), "--workers", "1", check=False,
               env={"ULAP_ARTIFACTS": str(tmp_path / "store"), "ULAP_REPORTS": str(tmp_path / "r")})
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]
    assert "'action'" in last and "shape [6]" in last and "expected [7]" in last, proc.stderr
