"""bench gate's bookkeeping: a re-run of some scenes keeps the others' rows; an unknown scene is refused by name."""

import json

import pytest

from ssnrb.bench import gate
from ssnrb.errors import SsnrbError


def test_a_rerun_keeps_only_the_scenes_it_does_not_run_and_only_when_trained_alike(tmp_path):
    earlier = tmp_path / "gate.json"
    earlier.write_text(json.dumps({"steps": 2000, "seeds": 3, "scenes": {"bunny": [1], "gem": [2]}}))
    assert gate.kept_scenes(earlier, ["gem", "tir"], 2000, 3) == {"bunny": [1]}
    assert gate.kept_scenes(earlier, ["tir"], 500, 3) == {}  # other steps: nothing kept
    assert gate.kept_scenes(earlier, ["tir"], 2000, 1) == {}
    assert gate.kept_scenes(tmp_path / "none.json", ["tir"], 2000, 3) == {}


def test_an_unknown_scene_is_refused_naming_the_choices(tmp_path):
    with pytest.raises(SsnrbError, match="unknown scene 'teapot'.*offscreen"):
        gate._blend(None, "teapot")
