def run(ctx):
    """An order-only gate: its check fails when total.label is "reject"."""
    label = ctx.params["total"]["label"]
    ctx.require("label accepted", label != "reject", f"total.label is {label!r}")
    (ctx.out / "gate.txt").write_text(f"{ctx.params['numbers']['count']} {label}\n")
