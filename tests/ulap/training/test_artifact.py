"""train.json as a typed record: written and read back unchanged, bad files refused in one line."""
import json

import pytest

from ulap.training.artifact import TrainInfo
from ulap.training.checkpoint import TrainingError


def test_train_info_round_trips_and_keeps_the_bytes_of_a_dict_dump(tmp_path):
    info = TrainInfo(tasks=["lift", "stack"], members=2, encoder="efficientnet-lite0", grid=7, horizon=16,
                     examples=10, risk_k=4, partitions=[{"train": [1], "val": [2], "test": [3]}], selected_epochs=[3, 4],
                     instructions={"lift": "lift the cube", "stack": "stack the cubes"})
    info.write(tmp_path)
    assert TrainInfo.read(tmp_path) == info and info.task_index("stack") == 1
    as_dict = json.dumps(info.to_dict(), indent=1, sort_keys=True) + "\n"
    assert (tmp_path / "train.json").read_text() == as_dict


@pytest.mark.parametrize("text, needle", [
    ("[1]", "expected a JSON object"),
    ("{not json", "not a readable train.json"),
    ('{"tasks": ["lift"], "members": 2, "encoder": "e", "grid": 7, "colour": 1}', "unknown fields ['colour']"),
    ('{"tasks": ["lift"], "encoder": "e", "grid": 7}', "missing fields ['members']"),
    ('{"tasks": ["lift"], "members": 0, "encoder": "e", "grid": 7}', "field 'members': expected an integer >= 1"),
    ('{"tasks": [], "members": 1, "encoder": "e", "grid": 7}', "field 'tasks': expected a non-empty list"),
])
def test_bad_train_json_is_one_line_naming_file_and_field(tmp_path, text, needle):
    (tmp_path / "train.json").write_text(text)
    with pytest.raises(TrainingError) as info:
        TrainInfo.read(tmp_path)
    assert needle in str(info.value) and str(tmp_path / "train.json") in str(info.value) and "\n" not in str(info.value)
