"""`ulap params --preset NAME [--tasks N] [--grid G] [--no-state-mlp] [--no-history]`: trainable parameters
of a ULAP preset, per module and total; the ablation options (paper App. "Ablation studies") also print
the difference from the preset itself."""
from __future__ import annotations

import argparse
import sys
from dataclasses import replace

from ulap.predictor.model import (
    PRESETS,
    ULAP,
    ModelConfigError,
    count_parameters,
    parameter_breakdown,
    preset_config,
)


def params_table(name: str, num_tasks: int | None = None, **ablation) -> list[tuple[str, int]]:
    """(module, trainable parameters) rows: trunk parts, trunk, state_mlp, head, total. `ablation`:
    ULAPConfig fields replaced in the preset (grid, state_mlp, history)."""
    model = ULAP(replace(preset_config(name, num_tasks), **ablation))
    rows = [(f"trunk.{child}", count_parameters(module)) for child, module in model.trunk.named_children()]
    own = sum(p.numel() for p in model.trunk.parameters(recurse=False))
    rows.append(("trunk.embeddings (pos/type/agg)", own))
    split = parameter_breakdown(model)
    return rows + [("trunk", split["trunk"]), ("state_mlp", split["state_mlp"]), ("head", split["head"]),
                   ("total", split["total"])]


def cli_main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="ulap params", description=__doc__)
    parser.add_argument("--preset", required=True, help=f"one of: {', '.join(sorted(PRESETS))}")
    parser.add_argument("--tasks", type=int, default=None, help="override the number of task embeddings")
    parser.add_argument("--grid", type=int, choices=(1, 7, 14), default=None, help="token grid per view (App. E.3)")
    parser.add_argument("--no-state-mlp", action="store_true", help="input ablation: no state MLP branch")
    parser.add_argument("--no-history", action="store_true", help="input ablation: no executed-action history")
    args = parser.parse_args(argv)
    ablation = {**({"grid": args.grid} if args.grid is not None else {}),
                **({"state_mlp": False} if args.no_state_mlp else {}), **({"history": False} if args.no_history else {})}
    try:
        rows = params_table(args.preset, args.tasks, **ablation)
        plain = params_table(args.preset, args.tasks)[-1][1] if ablation else None
    except ModelConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    preset = PRESETS[args.preset]
    config = replace(preset_config(args.preset, args.tasks), **ablation)
    print(f"preset {args.preset}: H={config.horizon} Da={config.action_dim} Dp={config.proprio_dim} "
          f"views={config.num_views} grid={config.grid}x{config.grid} tasks={config.num_tasks} "
          f"language={config.language_dim} tokens={config.num_tokens}"
          + ("" if config.state_mlp else " no-state-mlp") + ("" if config.history else " no-history")
          + f"  ({preset.source})")
    width = max(len(name) for name, _ in rows)
    for name, count in rows:
        print(f"  {name:<{width}}  {count:>10,}")
    total = rows[-1][1]
    if plain is not None:
        print(f"  vs preset {args.preset}: {total - plain:+,} ({', '.join(f'{k}={v}' for k, v in ablation.items())})")
    elif preset.paper_params is not None and args.tasks is None:
        verdict = "matches" if total == preset.paper_params else f"differs by {total - preset.paper_params:+,}"
        print(f"  paper: {preset.paper_params:,} trainable parameters ({verdict})")
    return 0


if __name__ == "__main__":
    raise SystemExit(cli_main())
