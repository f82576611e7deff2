import json

import pytest

from mvgnerf.data.split import make_split
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError


def test_manifest_records_stages_split_and_survives_reopening(tmp_path):
    ws = Workspace(tmp_path / "ws")
    with pytest.raises(MvgnerfError, match="not an mvgnerf workspace"):
        ws.read_manifest()
    ws.update(split=make_split(["a", "b", "c", "d"], 0.25, 1).to_dict())
    ws.record_stage("sfm", {"matcher": "exhaustive"}, {"sparse": "sparse"}, 1.23456, registered=4)
    again = Workspace(tmp_path / "ws")
    entry = again.stage("sfm")
    assert entry["config"] == {"matcher": "exhaustive"} and entry["registered"] == 4 and entry["seconds"] == 1.235
    assert len(again.split().test) == 1
    assert again.stage("mvs") is None
    with pytest.raises(MvgnerfError, match="no 'mvs' results"):
        again.require_stage("mvs", hint="run mvgnerf mvs")
    with pytest.raises(MvgnerfError, match="normalisation"):
        again.normalization()


def test_corrupt_manifest_is_a_clear_error(tmp_path):
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(MvgnerfError, match="not valid JSON"):
        Workspace(tmp_path).read_manifest()
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "other"}))
    with pytest.raises(MvgnerfError, match="not an mvgnerf manifest"):
        Workspace(tmp_path).read_manifest()
