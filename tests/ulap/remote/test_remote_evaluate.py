"""A closed-loop evaluation with the teacher served over the wire gives exactly the in-process rows."""
import pytest

from ulap.jobs.policies import build_policy
from ulap.jobs.evaluate import Condition, evaluate_episode
from ulap.sim.initial_states import make_initial_states

pytestmark = pytest.mark.slow


def test_served_teacher_matches_in_process():
    rec = make_initial_states("lift", "eval", 1, 5)[0]
    rec["state"] = [float(x) for x in rec["state"]]
    base = {"init": rec, "camera_size": 64, "chunk_length": 16, "stride": 4, "train_dir": "", "backend": "torch",
            "threads": 1, "task_index": 0, "save_episode": False}
    for cond in (Condition("vla_only", "vla_only", "vla_only", 16), Condition("longer_chunk_H24", "longer_chunk", "vla_only", 24),
                 Condition("latency_vla_only_k3", "latency_vla_only", "vla_only", 8, "", 0, 3)):   # 3 elapsed + 8 <= 16
        local = evaluate_episode(dict(base, condition=cond.to_dict(), policy="teacher"))["row"]
        remote = evaluate_episode(dict(base, condition=cond.to_dict(), policy="served:teacher"))["row"]
        assert remote == local and local["steps"] > 0


def test_unknown_served_policy_is_one_line():
    with pytest.raises(ValueError, match="did you mean 'teacher'"):
        build_policy("served:teachr", 16)
