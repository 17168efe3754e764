"""ACT conditions of `evaluate.baselines` (paper App. B: fractions 0.2/0.5/0.8/0.9/1.0): names `act_rho<r>`
with r a canonical local fraction, one fixed-scheduler Condition each, and the registered controller."""
from __future__ import annotations

from ulap.baselines.act.controller import ACTController, view_featurizer
from ulap.control.conditions import Condition
from ulap.control.controllers import EpisodeSetup, Timed, register_controller
from ulap.control.schedulers import format_fraction, parse_fraction

ACT_PREFIX = "act_rho"
PAPER_FRACTIONS = ("0.2", "0.5", "0.8", "0.9", "1.0")
ACT_BASELINES = tuple(f"{ACT_PREFIX}{r}" for r in PAPER_FRACTIONS)


def act_fraction(name: str) -> str | None:
    """The canonical fraction of an `act_rho<r>` name, None if `name` is not one; ValueError if r is malformed."""
    if not name.startswith(ACT_PREFIX):
        return None
    text = name[len(ACT_PREFIX):]
    try:
        canon = format_fraction(parse_fraction(text))
    except ValueError:
        raise ValueError(f"evaluate.baselines: {name!r}: expected act_rho<local fraction in (0, 1]>, "
                         f"e.g. {ACT_BASELINES[1]!r}") from None
    if canon != text:
        raise ValueError(f"evaluate.baselines: {name!r}: write the fraction canonically, {ACT_PREFIX}{canon}")
    return canon


def act_condition(name: str, horizon: int) -> Condition:
    """Fixed scheduler at rho, H actions per query (the VLA's chunk length), no ULAP member."""
    return Condition(name, "act", "fixed", horizon, act_fraction(name), 0)


@register_controller("act")
def _act(setup: EpisodeSetup) -> Timed:
    policy, encoder = setup.resource("act_policy"), setup.resource("frame_encoder")
    if policy is None or encoder is None:
        raise ValueError(f"condition {setup.cond.name}: the evaluate item has no ACT checkpoint or frame encoder")
    if setup.task not in policy.tasks:
        raise ValueError(f"condition {setup.cond.name}: ACT was trained on {policy.tasks}, not {setup.task!r}")
    layout = setup.layout()
    setup.vla.reset(setup.task, setup.seed)
    ctrl = ACTController(setup.vla, policy, view_featurizer(encoder), setup.cond.rho, policy.tasks.index(setup.task),
                         layout.low, layout.high, layout.gripper,
                         gripper_bounds=(layout.low, layout.high) if setup.action is not None else (-1.0, 1.0))
    return Timed(ctrl, setup.vla)
