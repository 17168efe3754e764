"""The interleaving check of a benchmark teacher: can it take over after another policy acted?

In VLA-ULAP the remote VLA is called only at some chunk boundaries and the local predictor fills
the others (paper §3, "Scheduling and closed-loop execution"). When a scripted teacher plays the
VLA, its next chunk must therefore depend only on the simulator state and the task, never on
whether the previous chunk was its own. The check: a stand-in for a near-perfect local predictor,
the teacher's own chunk planned from the current state with its arm dims (position and rotation
deltas) shifted by NUDGE, takes the local ('L') decisions of the fixed accumulator scheduler
(ulap.control.schedulers.FixedScheduler) in the real closed-loop runner
(ulap.control.rollout.run_episode). A teacher that keeps the contract succeeds about as often at
rho = 0.5 and 0.75 as VLA-only; one that loses its place whenever it did not plan the last chunk
falls behind (SO-101's phase machine did, before it re-entered every phase from the state).

Nothing renders: teachers read the privileged state, and the controller reports needs_images False.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from ulap.control.rollout import run_episode
from ulap.control.schedulers import LOCAL, VLA, fixed_schedule, format_fraction, parse_fraction
from ulap.policies.benchmark_teachers import make_teacher
from ulap.sim.benchmark import DEFAULT_PLACEMENT, BenchmarkEnv
from ulap.sim.registry import make_env
from ulap.sim.disturbances import Disturbances
from ulap.sim.initial_states import derive_seed

NUDGE = 1e-4            # action units added to every arm dim of the stand-in's chunk
RHOS = ("0.5", "0.75")  # local fractions checked besides VLA-only
VLA_ONLY = "vla_only"
SLACK = 1               # episodes by which a rho may trail VLA-only and still pass


def nudged(chunk: np.ndarray, env: BenchmarkEnv, nudge: float = NUDGE) -> np.ndarray:
    """`chunk` with `nudge` added to the arm dims (env.action.position + rotation), clipped to the
    action bounds (a saturated dim stays at its bound), float32."""
    a = env.action
    out = np.array(chunk, dtype=np.float64)
    arm = list(a.position) + list(a.rotation)
    out[:, arm] += nudge
    return np.clip(out, np.asarray(a.low), np.asarray(a.high)).astype(np.float32)


class InterleavedTeacher:
    """run_episode controller: decision i is the teacher's chunk ('V') or the nudged stand-in's
    ('L'), as `schedule` (a string of V/L, one per decision) says; the stand-in is a second teacher
    instance, so the 'V' teacher only ever sees its own calls, as a remote VLA would."""

    def __init__(self, vla, local, env: BenchmarkEnv, schedule: str, nudge: float = NUDGE):
        self.vla, self.local, self.env, self.schedule, self.nudge = vla, local, env, schedule, nudge

    def needs_images(self, decision: int) -> bool:
        return False

    def planned_source(self, decision: int) -> str:
        if decision >= len(self.schedule):
            raise ValueError(f"interleaving: decision {decision} is past the {len(self.schedule)}-decision schedule")
        return self.schedule[decision]

    def decide(self, decision: int, obs: dict, history: np.ndarray) -> tuple[np.ndarray, str]:
        source = self.planned_source(decision)
        if source == VLA:
            return self.vla.act(obs), VLA
        return nudged(self.local.act(obs), self.env, self.nudge), LOCAL


@dataclass(frozen=True)
class InterleavingCheck:
    """Successes per condition ("vla_only", then each rho as format_fraction text) over `seeds`."""
    benchmark: str
    task: str
    seeds: tuple[int, ...]
    successes: dict[str, int]
    per_seed: dict[str, tuple[bool, ...]] = field(repr=False)

    @property
    def episodes(self) -> int:
        return len(self.seeds)

    def passed(self, slack: int = SLACK) -> bool:
        """Every rho within `slack` episodes of VLA-only (more successes than VLA-only also pass)."""
        base = self.successes[VLA_ONLY]
        return all(n >= base - slack for c, n in self.successes.items() if c != VLA_ONLY)


def verdict(check: InterleavingCheck, slack: int = SLACK) -> str:
    """One line: pass/FAIL, the benchmark task and each condition's successes."""
    n = check.episodes
    parts = [f"{'VLA-only' if c == VLA_ONLY else 'rho ' + c} {k}/{n}" for c, k in check.successes.items()]
    word = "pass" if check.passed(slack) else "FAIL"
    return (f"{word}: {check.benchmark}/{check.task} nudged-teacher interleaving, {', '.join(parts)} "
            f"(pass: each rho within {slack} of VLA-only)")


def record_seeds(benchmark: str, task: str, split: str, count: int, base_seed: int,
                 placement: str = DEFAULT_PLACEMENT) -> list[int]:
    """Seeds of initial states 0 .. count-1 of a set, as ulap.sim.initial_states.make_record draws them."""
    return [derive_seed(task, split, i, base_seed, benchmark, placement) for i in range(int(count))]


def _disturbances(spec) -> Disturbances | None:
    d = spec if isinstance(spec, Disturbances) or spec is None else Disturbances.from_dict(spec)
    return d if d is not None and d.enabled else None


def run_condition(env: BenchmarkEnv, seed: int, rho, chunk_length: int, exec_horizon: int,
                  placement: str = DEFAULT_PLACEMENT, teacher_factory: Callable = make_teacher) -> bool:
    """One episode from initial state `seed`: VLA-only when rho is None, else the fixed scheduler at
    rho with the nudged stand-in on its local decisions. Returns success."""
    env.reset(int(seed), placement)
    decisions = -(-env.max_steps // exec_horizon) + 1
    schedule = VLA * decisions if rho is None else fixed_schedule(rho, decisions)
    vla, local = teacher_factory(env, chunk_length), teacher_factory(env, chunk_length)
    vla.reset(env.task.id, int(seed))
    local.reset(env.task.id, int(seed))
    result = run_episode(env, InterleavedTeacher(vla, local, env, schedule), max_steps=env.max_steps,
                         exec_horizon=exec_horizon, history_length=exec_horizon)
    return bool(result.success)


def nudged_teacher_check(benchmark: str, task: str, seeds: Sequence[int], chunk_length: int = 16,
                         exec_horizon: int | None = None, disturbances=None, *,
                         rhos: Sequence = RHOS, placement: str = DEFAULT_PLACEMENT, camera_size: int = 64,
                         env: BenchmarkEnv | None = None,
                         teacher_factory: Callable = make_teacher) -> InterleavingCheck:
    """VLA-only and each rho of `rhos` with the nudged teacher on the local decisions, one episode per
    initial-state seed (seeds as make_record derives them; `record_seeds` gives a set's). The env is
    ulap.sim.registry.make_env(benchmark, task, camera_size, disturbances=...) unless `env` is given
    (then it must be that benchmark's task). `disturbances`: None, a Disturbances or its manifest
    mapping. `teacher_factory(env, H)` builds each teacher (default the benchmark's make_teacher)."""
    exec_horizon = int(chunk_length if exec_horizon is None else exec_horizon)
    own = env is None
    if own:
        env = make_env(benchmark, task, int(camera_size), disturbances=_disturbances(disturbances))
    elif (env.benchmark, env.task.id) != (benchmark, task):
        raise ValueError(f"interleaving: env is {env.benchmark}/{env.task.id}, not {benchmark}/{task}")
    try:
        conditions = [(VLA_ONLY, None)] + [(format_fraction(parse_fraction(r)), r) for r in rhos]
        per_seed = {name: tuple(run_condition(env, s, rho, int(chunk_length), exec_horizon, placement,
                                              teacher_factory) for s in seeds)
                    for name, rho in conditions}
    finally:
        if own:
            env.close()
    return InterleavingCheck(benchmark, task, tuple(int(s) for s in seeds),
                             {name: int(sum(ok)) for name, ok in per_seed.items()}, per_seed)
