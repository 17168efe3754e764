"""Small readers of upstream artifacts that several stages share."""
from __future__ import annotations


def base_policy(ctx) -> str:
    """The chain's base policy (the "VLA") as a policy spec: collect.policy, with "learned" bound to the
    `base` stage's checkpoint directory (ulap.jobs.policies.build_policy reads `learned:DIR`)."""
    policy = ctx.params["collect"]["policy"]
    return f"learned:{ctx.input('base').path}" if policy == "learned" else policy
