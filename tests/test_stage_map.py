"""Context.map's `group`: items of one group are handed out together, results come back in item order."""
from pipeline.stage import Context


def test_grouped_items_run_together_and_results_keep_item_order(tmp_path):
    seen = []

    def mapper(fn, items, desc):
        seen.extend(items)
        return [fn(it) for it in items]

    ctx = Context(stage="s", out=tmp_path, params={}, manifest=None, inputs={}, mapper=mapper, key="k", root=tmp_path)
    items = [{"task": t, "i": i} for i, t in enumerate("abcabcab")]
    out = ctx.map(lambda it: it["i"] * 10, items, group=lambda it: it["task"])
    assert out == [i * 10 for i in range(8)]
    assert [it["task"] for it in seen] == list("aaabbbcc") and [it["i"] for it in seen] == [0, 3, 6, 1, 4, 7, 2, 5]
    seen.clear()
    ctx.map(lambda it: it, items)
    assert seen == items   # without a group: as given
