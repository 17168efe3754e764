"""Policy factories by name: `make_policy("teacher", chunk_length=16)`.

Others register their policies (ULAP, remote VLA clients) by adding an entry to FACTORIES."""
from __future__ import annotations

import difflib
from typing import Callable

from ulap.policies.base import Policy
from ulap.policies.robosuite_teacher import Teacher


def _teacher(**kwargs) -> Policy:
    return Teacher(**kwargs)


FACTORIES: dict[str, Callable[..., Policy]] = {
    "teacher": _teacher,  # scripted waypoint expert on privileged state; task chosen at reset
}


def policy_names() -> list[str]:
    return sorted(FACTORIES)


def make_policy(name: str, **kwargs) -> Policy:
    """Build the named policy; an unknown name is a one-line ValueError with the closest match."""
    if name not in FACTORIES:
        close = difflib.get_close_matches(str(name), FACTORIES, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(f"unknown policy {name!r}{hint}; valid policies: {', '.join(policy_names())}")
    try:
        return FACTORIES[name](**kwargs)
    except TypeError as e:
        raise ValueError(f"policy {name!r}: bad arguments {sorted(kwargs)} ({e})") from None
