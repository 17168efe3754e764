"""The stage context: Context.map's `group` (items of one group handed out together, results in item
order) and what an output may cite of its inputs (their content, never their keys)."""
import re
from pathlib import Path

from pipeline.stage import Context, InputArtifact

ROOT = Path(__file__).resolve().parents[2]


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


def test_an_inputs_content_id_follows_its_files_not_its_key(tmp_path):
    a = InputArtifact(stage="evaluate", key="1" * 64, path=tmp_path, files={"x.csv": "ab", "y.csv": "cd"}, counts={})
    b = InputArtifact(stage="evaluate", key="2" * 64, path=tmp_path, files={"y.csv": "cd", "x.csv": "ab"}, counts={},
                      volatile=frozenset({"timing.csv"}))
    c = InputArtifact(stage="evaluate", key="1" * 64, path=tmp_path, files={"x.csv": "ab", "y.csv": "ce"}, counts={})
    assert a.content_id == b.content_id != c.content_id and len(a.content_id) == 16


def test_no_stage_writes_an_inputs_key_into_its_outputs():
    """An input's key is outside the reading stage's key (inputs enter keys by content): printing it
    would give different bytes under one key."""
    offenders = [f"{p.name}:{n}" for p in sorted((ROOT / "stages").glob("*.py"))
                 for n, line in enumerate(p.read_text().splitlines(), 1)
                 if re.search(r"\.(input|instances)\(.*\)\S*\.key\b|\ba\.key\[|_art\(.*\)\.key\b", line)]
    assert not offenders, offenders


def test_every_stage_declares_its_outputs_and_writes_through_them():
    from stages.app import build_app

    assert [s.name for s in build_app().stages if not s.outputs] == []
    literal = [f"{p.name}:{n}" for p in sorted((ROOT / "stages").glob("*.py"))
               for n, line in enumerate(p.read_text().splitlines(), 1) if 'ctx.out / "' in line]
    assert not literal, literal   # ctx.output("name") checks the name against the declaration


def test_imap_unordered_names_each_result_by_its_item_and_passes_fresh_on(tmp_path):
    calls = []

    def streamer(fn, items, desc, **kw):
        calls.append(kw)
        return reversed(list(enumerate(fn(it) for it in items)))   # finishing in any order

    ctx = Context(stage="s", out=tmp_path, params={}, manifest=None, inputs={}, mapper=None, key="k", root=tmp_path,
                  streamer=streamer)
    items = [{"task": t, "i": i} for i, t in enumerate("abcabcab")]
    pairs = list(ctx.imap_unordered(lambda it: it["i"], items, group=lambda it: it["task"]))
    assert sorted(pairs) == [(i, i) for i in range(8)] and pairs != sorted(pairs)
    assert ctx.map(lambda it: it["i"] * 10, items, group=lambda it: it["task"], fresh=True) == [i * 10 for i in range(8)]
    assert ctx.map(lambda it: it["i"], items[:2], retire=True) == [0, 1]
    assert calls == [{}, {"fresh": True}, {"retire": True}]
    # without a streamer, the mapper's list is handed out in item order
    plain = Context(stage="s", out=tmp_path, params={}, manifest=None, inputs={}, key="k", root=tmp_path,
                    mapper=lambda fn, items, desc: [fn(it) for it in items])
    assert list(plain.imap_unordered(lambda it: it["i"] * 2, items[:3])) == [(0, 0), (1, 2), (2, 4)]
