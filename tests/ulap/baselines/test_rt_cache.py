"""RT-Cache baseline (§4.2, App. B): exact cosine top-5 retrieval and chunk averaging."""
import numpy as np
import pytest

from ulap.baselines.rt_cache import (
    CHUNK_LENGTHS,
    RTCache,
    RTCacheController,
    following_chunks,
)


def memory(seed=0, n=200, f=32, tasks=("a", "b")):
    rng = np.random.default_rng(seed)
    keys = {t: rng.normal(size=(n, f)) * rng.uniform(0.5, 3.0, size=(n, 1)) for t in tasks}  # varied norms
    chunks = {t: rng.uniform(-1, 1, size=(n, 16, 7)).astype(np.float32) for t in tasks}
    return keys, chunks


def test_top5_matches_brute_force_cosine_search():
    keys, chunks = memory()
    cache = RTCache.build(keys, chunks)
    rng = np.random.default_rng(1)
    for task in ("a", "b"):
        k = keys[task]
        for _ in range(20):
            q = rng.normal(size=32)
            cos = np.array([row @ q / (np.linalg.norm(row) * np.linalg.norm(q)) for row in k])
            want = np.argsort(-cos, kind="stable")[:5]
            idx, sims = cache.neighbours(task, q)
            assert list(idx) == list(want)
            assert np.allclose(sims, cos[want], atol=1e-6)
            for length in CHUNK_LENGTHS:
                got = cache.query(task, q, length)
                assert got.shape == (length, 7) and got.dtype == np.float32
                assert np.allclose(got, chunks[task][want, :length].mean(axis=0), atol=1e-6)


def test_identical_query_retrieves_the_stored_frame_first():
    keys, chunks = memory(seed=2)
    cache = RTCache.build(keys, chunks)
    for i in (0, 17, 199):
        idx, sims = cache.neighbours("b", keys["b"][i] * 7.0)  # same direction, any scale
        assert idx[0] == i and sims[0] == pytest.approx(1.0)


def test_ties_go_to_the_lower_index_and_memories_are_per_task():
    keys = {"a": np.array([[1.0, 0.0]] * 3 + [[0.0, 1.0]] * 3), "b": np.array([[0.0, 1.0]] * 6)}
    chunks = {t: np.arange(6 * 4 * 1, dtype=np.float32).reshape(6, 4, 1) for t in keys}
    cache = RTCache.build(keys, chunks, top_k=2)
    assert list(cache.neighbours("a", [0.0, 2.0])[0]) == [3, 4]
    assert list(cache.neighbours("b", [1.0, 0.0])[0]) == [0, 1]
    assert np.allclose(cache.query("a", [1.0, 0.0], 2), (chunks["a"][0, :2] + chunks["a"][1, :2]) / 2)


def test_following_chunks_pad_with_the_final_action():
    acts = np.arange(5, dtype=np.float32)[:, None] * np.ones((1, 7), np.float32)
    fc = following_chunks(acts, 4)
    assert fc.shape == (5, 4, 7)
    assert list(fc[0, :, 0]) == [0, 1, 2, 3] and list(fc[3, :, 0]) == [3, 4, 4, 4] and list(fc[4, :, 0]) == [4] * 4


def test_round_trip_and_bad_inputs():
    keys, chunks = memory(seed=3, n=20)
    cache = RTCache.build(keys, chunks)
    again = RTCache.from_arrays(*cache.to_arrays())
    q = np.random.default_rng(4).normal(size=32)
    assert np.array_equal(cache.query("a", q, 8), again.query("a", q, 8))
    with pytest.raises(ValueError, match="feature"):
        cache.query("a", np.zeros(31), 8)
    with pytest.raises(ValueError, match="chunk_length"):
        cache.query("a", q, 17)
    with pytest.raises(ValueError, match="task"):
        cache.query("zz", q, 4)
    with pytest.raises(ValueError, match="following_chunks_by_task"):
        RTCache.build(keys, {"a": chunks["a"]})


def test_controller_retrieves_without_vla_calls():
    keys, chunks = memory(seed=5, n=30)
    cache = RTCache.build(keys, chunks)
    ctl = RTCacheController(cache, 6, featurize=lambda obs: obs["feature"])
    ctl.reset("a", 0)
    assert ctl.needs_images(0)
    chunk, src = ctl.decide(0, {"task": "a", "feature": keys["a"][3]}, None)
    assert src == "L" and chunk.shape == (6, 7)
    assert ctl.counters == {"decisions": 1, "vla_calls": 0, "local_calls": 1}


def test_controller_binarizes_the_averaged_gripper_like_the_ulap_ensemble():
    """App. B: the averaged chunk goes through the evaluator's usual gripper binarization, as ULAP's
    ensemble average does (ulap.predictor.ensemble.combine_chunks): arm dims are the clipped mean of the
    top-5 chunks, the gripper is +1 where the mean is >= 0 and -1 elsewhere."""
    from ulap.predictor.ensemble import combine_chunks

    keys, chunks = memory(seed=7, n=40)
    grip = np.array([1, 1, -1, -1, 1, -1, 1, 1], np.float32)          # per step, one pattern per neighbour
    for task in chunks:
        chunks[task][..., 6] = np.where(np.random.default_rng(1).random(chunks[task].shape[:2]) < 0.5, -1.0, 1.0)
        chunks[task][:5, :8, 6] = np.stack([np.roll(grip, k) for k in range(5)])
    cache = RTCache.build(keys, chunks)
    ctl = RTCacheController(cache, 8, featurize=lambda obs: obs["feature"])
    ctl.reset("a", 0)
    q = keys["a"][2]
    chunk, src = ctl.decide(0, {"task": "a", "feature": q}, None)
    idx, _ = cache.neighbours("a", q)
    raw = cache.query("a", q, 8)                                       # the plain average, gripper continuous
    assert src == "L" and set(np.unique(chunk[:, 6])) <= {-1.0, 1.0}
    assert np.any((raw[:, 6] != 1) & (raw[:, 6] != -1))                # averaging does leave fractions
    np.testing.assert_array_equal(chunk[:, 6], np.where(raw[:, 6] >= 0, 1.0, -1.0))
    np.testing.assert_array_equal(chunk, combine_chunks(cache.chunks["a"][idx, :8], -1.0, 1.0))
    np.testing.assert_allclose(chunk[:, :6], raw[:, :6], atol=1e-6)
