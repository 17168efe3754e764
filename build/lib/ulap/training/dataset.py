"""Training examples, episode-level splits and training-only normalization (paper §3, App. B).

An example at a recorded frame with control step t pairs the current views' frozen features, the
proprioception p_t and the previous H executed actions a_{t-H..t-1} with the next H actions a_{t..t+H-1}.
Frames are used every `stride` control steps (t % stride == 0; paper: 4) and only from successful
episodes (App. B). By default t >= H (a full executed history exists, as at every deployed local
decision, which always follows the initial VLA chunk); `pad_history=True` zero-pads earlier histories.
Targets running past the episode end repeat the last executed action and are masked out of the loss
and of the validation RMSE (`tail="mask"`); `tail="drop"` keeps only complete targets.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field

import numpy as np


class DatasetError(ValueError):
    """Malformed episode, partition or statistics (one line)."""


@dataclass
class Examples:
    features: np.ndarray   # float16 [N, V, C, g, g]
    proprio: np.ndarray    # float32 [N, Dp]
    history: np.ndarray    # float32 [N, H, Da]
    target: np.ndarray     # float32 [N, H, Da]
    mask: np.ndarray       # bool [N, H]: target step lies inside the episode
    task: np.ndarray       # int64 [N]
    episode: np.ndarray    # int64 [N]: index into episode_ids
    step: np.ndarray       # int64 [N]: control step t
    episode_ids: list[str] = field(default_factory=list)
    episode_tasks: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return int(self.task.shape[0])

    def rows(self, episode_ids) -> np.ndarray:
        """Indices of the examples whose episode is in `episode_ids`."""
        wanted = set(episode_ids)
        keep = np.array([e in wanted for e in self.episode_ids], dtype=bool)
        return np.flatnonzero(keep[self.episode]) if len(self) else np.zeros(0, np.int64)

    def episode_task_map(self) -> dict[str, int]:
        return dict(zip(self.episode_ids, self.episode_tasks))


def _field(ep: dict, key: str, where: str):
    if key not in ep:
        raise DatasetError(f"{where}: missing field {key!r}")
    return ep[key]


def build_examples(episodes: list[dict], horizon: int, stride: int = 4, pad_history: bool = False,
                   tail: str = "mask") -> Examples:
    """Examples from per-episode dicts (task_index, frame_steps [F], features [F, V, C, g, g],
    state [F, Dp], actions [T, Da], episode_id, success). Unsuccessful episodes are skipped."""
    if tail not in ("mask", "drop"):
        raise DatasetError(f"tail: expected 'mask' or 'drop', got {tail!r}")
    if horizon < 1 or stride < 1:
        raise DatasetError(f"horizon and stride must be >= 1, got {horizon} and {stride}")
    parts: dict[str, list] = {k: [] for k in ("features", "proprio", "history", "target", "mask", "task",
                                               "episode", "step")}
    ids, tasks, shape0 = [], [], None
    for n, ep in enumerate(episodes):
        where = f"episode {ep.get('episode_id', n)!r}" if isinstance(ep, dict) else f"episode #{n}"
        if not isinstance(ep, dict):
            raise DatasetError(f"{where}: expected a dict")
        if not bool(_field(ep, "success", where)):
            continue
        eid = str(_field(ep, "episode_id", where))
        if eid in ids:
            raise DatasetError(f"{where}: duplicate episode_id")
        steps = np.asarray(_field(ep, "frame_steps", where)).astype(np.int64)
        feats = np.asarray(_field(ep, "features", where))
        state = np.asarray(_field(ep, "state", where), dtype=np.float32)
        actions = np.asarray(_field(ep, "actions", where), dtype=np.float32)
        task = int(_field(ep, "task_index", where))
        f = steps.shape[0]
        if steps.ndim != 1 or feats.ndim != 5 or feats.shape[0] != f or state.ndim != 2 or state.shape[0] != f:
            raise DatasetError(f"{where}: frame_steps {steps.shape}, features {feats.shape}, state {state.shape}: "
                               f"expected [F], [F, V, C, g, g], [F, Dp] with the same F")
        if actions.ndim != 2 or actions.shape[0] < 1:
            raise DatasetError(f"{where}: actions shape {actions.shape}, expected [T, Da]")
        if shape0 is None:
            shape0 = (feats.shape[1:], state.shape[1], actions.shape[1])
        elif (feats.shape[1:], state.shape[1], actions.shape[1]) != shape0:
            raise DatasetError(f"{where}: feature/state/action shapes differ from the first episode's {shape0}")
        if task < 0 or np.any(np.diff(steps) <= 0) or (f and (steps[0] < 0 or steps[-1] >= actions.shape[0] + 1)):
            raise DatasetError(f"{where}: task_index must be >= 0 and frame_steps increasing within [0, T]")
        if not (np.all(np.isfinite(state)) and np.all(np.isfinite(actions)) and np.all(np.isfinite(feats))):
            raise DatasetError(f"{where}: features, state or actions contain NaN or inf")
        t_len = actions.shape[0]
        n_ep = len(ids)
        for i, t in enumerate(steps):
            if t % stride or t >= t_len or (t < horizon and not pad_history) or (tail == "drop" and t + horizon > t_len):
                continue
            hist = np.zeros((horizon, actions.shape[1]), np.float32)
            lo = max(0, t - horizon)
            hist[horizon - (t - lo):] = actions[lo:t]
            idx = np.minimum(np.arange(t, t + horizon), t_len - 1)
            parts["features"].append(feats[i].astype(np.float16))
            parts["proprio"].append(state[i])
            parts["history"].append(hist)
            parts["target"].append(actions[idx])
            parts["mask"].append(np.arange(t, t + horizon) < t_len)
            parts["task"].append(task)
            parts["episode"].append(n_ep)
            parts["step"].append(t)
        ids.append(eid)
        tasks.append(task)
    if not parts["task"]:
        raise DatasetError("no examples: no successful episode has a frame with a full history and a target "
                           f"(horizon {horizon}, stride {stride})")
    stack = {k: np.stack(v) for k, v in parts.items()}
    return Examples(features=stack["features"], proprio=stack["proprio"], history=stack["history"],
                    target=stack["target"], mask=stack["mask"].astype(bool), task=stack["task"].astype(np.int64),
                    episode=stack["episode"].astype(np.int64), step=stack["step"].astype(np.int64),
                    episode_ids=ids, episode_tasks=tasks)


# ----------------------------------------------------------------------------- splits (App. B)

@dataclass(frozen=True)
class Partition:
    train: tuple[str, ...]
    val: tuple[str, ...]
    test: tuple[str, ...]

    def to_dict(self) -> dict:
        return {"train": list(self.train), "val": list(self.val), "test": list(self.test)}

    @classmethod
    def from_dict(cls, data: dict, where: str = "partition") -> "Partition":
        try:
            return cls(*(tuple(str(e) for e in data[k]) for k in ("train", "val", "test")))
        except (KeyError, TypeError):
            raise DatasetError(f"{where}: expected lists 'train', 'val', 'test'") from None


def _key(seed: int, episode_id: str) -> str:
    """Order key from the item's identity and the seed (never from list order)."""
    return hashlib.sha256(f"{seed}/{episode_id}".encode()).hexdigest()


def _by_task(episode_tasks: dict[str, int]) -> dict[int, list[str]]:
    out: dict[int, list[str]] = {}
    for eid, task in sorted(episode_tasks.items()):
        out.setdefault(int(task), []).append(eid)
    return out


def split_counts(n: int, fractions=(0.7, 0.15, 0.15)) -> tuple[int, int, int]:
    """Per-task (train, val, test) counts: val/test rounded half up, at least one training episode."""
    n_val = math.floor(n * fractions[1] + 0.5)
    n_test = math.floor(n * fractions[2] + 0.5)
    while n - n_val - n_test < 1 and (n_val or n_test):
        if n_test >= n_val:
            n_test -= 1
        else:
            n_val -= 1
    return n - n_val - n_test, n_val, n_test


def split_episodes(episode_tasks: dict[str, int], seed: int, fractions=(0.7, 0.15, 0.15)) -> Partition:
    """Episode-level 70/15/15 train/val/test split within each task (App. B)."""
    if abs(sum(fractions) - 1.0) > 1e-9 or min(fractions) < 0:
        raise DatasetError(f"split fractions {fractions} must be non-negative and sum to 1")
    train, val, test = [], [], []
    for task, ids in _by_task(episode_tasks).items():
        ids = sorted(ids, key=lambda e: _key(seed, e))
        _, n_val, n_test = split_counts(len(ids), fractions)
        test += ids[:n_test]
        val += ids[n_test:n_test + n_val]
        train += ids[n_test + n_val:]
    return Partition(tuple(sorted(train)), tuple(sorted(val)), tuple(sorted(test)))


def repartition(partition: Partition, episode_tasks: dict[str, int], seed: int) -> Partition:
    """Ensemble member split (App. B "Optional ensemble"): reshuffle train/val within each task with
    another seed, preserving their per-task counts; the test split stays unchanged."""
    val_set = set(partition.val)
    pool = {e: episode_tasks[e] for e in partition.train + partition.val}
    train, val = [], []
    for task, ids in _by_task(pool).items():
        n_val = sum(e in val_set for e in ids)
        ids = sorted(ids, key=lambda e: _key(seed, e))
        val += ids[:n_val]
        train += ids[n_val:]
    return Partition(tuple(sorted(train)), tuple(sorted(val)), partition.test)


def member_partitions(episode_tasks: dict[str, int], split_seed: int, member_seeds) -> list[Partition]:
    """Member 0 uses the base split; member k >= 1 repartitions train/val with member_seeds[k]."""
    base = split_episodes(episode_tasks, split_seed)
    return [base if k == 0 else repartition(base, episode_tasks, s) for k, s in enumerate(member_seeds)]


# ----------------------------------------------------------------------------- normalization

@dataclass(frozen=True)
class NormStats:
    action_mean: tuple[float, ...]
    action_std: tuple[float, ...]
    proprio_mean: tuple[float, ...]
    proprio_std: tuple[float, ...]
    history_mean: tuple[float, ...]
    history_std: tuple[float, ...]

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v, np.float32) for k, v in self.to_dict().items()}

    def to_dict(self) -> dict:
        return {k: list(getattr(self, k)) for k in self.__dataclass_fields__}

    @classmethod
    def from_dict(cls, data, where: str = "stats", action_dim: int | None = None,
                  proprio_dim: int | None = None) -> "NormStats":
        if not isinstance(data, dict):
            raise DatasetError(f"{where}: normalization statistics missing")
        missing = [k for k in cls.__dataclass_fields__ if k not in data]
        if missing:
            raise DatasetError(f"{where}: normalization statistics missing {missing}")
        out = cls(**{k: tuple(float(x) for x in data[k]) for k in cls.__dataclass_fields__})
        dims = {"action": action_dim, "history": action_dim, "proprio": proprio_dim}
        for name, dim in dims.items():
            mean, std = getattr(out, f"{name}_mean"), getattr(out, f"{name}_std")
            if (dim is not None and (len(mean) != dim or len(std) != dim)) or len(mean) != len(std) \
                    or not all(s > 0 and math.isfinite(s) for s in std):
                raise DatasetError(f"{where}: {name} statistics have {len(mean)}/{len(std)} entries "
                                   f"(expected {dim}) or non-positive std")
        return out


def _mean_std(x: np.ndarray) -> tuple[tuple[float, ...], tuple[float, ...]]:
    x = x.astype(np.float64)
    mean, std = x.mean(0), x.std(0)
    std = np.where(std < 1e-6, 1.0, std)  # constant dimension: leave unscaled
    return tuple(float(v) for v in mean), tuple(float(v) for v in std)


def compute_stats(examples: Examples, train_ids) -> NormStats:
    """Mean/std of actions (valid target steps), proprio and history over the training partition only."""
    rows = examples.rows(train_ids)
    if rows.size == 0:
        raise DatasetError("compute_stats: the training partition has no examples")
    am, asd = _mean_std(examples.target[rows][examples.mask[rows]])
    pm, psd = _mean_std(examples.proprio[rows])
    hm, hsd = _mean_std(examples.history[rows].reshape(-1, examples.history.shape[-1]))
    return NormStats(am, asd, pm, psd, hm, hsd)
