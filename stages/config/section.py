"""The base of every manifest section (typed, frozen, unknown keys rejected, finite numbers) and
the validators several sections share."""
from __future__ import annotations

from typing import get_args, get_origin

from pydantic import BaseModel, ConfigDict, field_validator

from ulap.control.schedulers import parse_fraction
from ulap.sim.robosuite_tasks import task_spec


def _numeric_kind(ann) -> bool:
    args = [a for a in get_args(ann) if a is not type(None)] if get_origin(ann) is not None else [ann]
    return len(args) == 1 and args[0] in (int, float)


class Section(BaseModel):
    # every number of a manifest is finite: nan and inf pass no range check (`lr = inf` would train nothing)
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @field_validator("*", mode="before")
    @classmethod
    def _no_bool_for_numbers(cls, v, info):
        """TOML `true` is no count or rate (pydantic would read it as 1)."""
        if isinstance(v, bool) and info.field_name in cls.model_fields and \
                _numeric_kind(cls.model_fields[info.field_name].annotation):
            raise ValueError(f"expected a number, got the boolean {str(v).lower()}")
        return v


def known_task(name: str) -> str:
    task_spec(name)  # one-line ValueError with the closest match
    return name


def checked_fraction(text: str) -> str:
    parse_fraction(text)
    return text
