"""Bad input: each case is a clear MvgnerfError and leaves nothing half-written.

Read-only output: the tests run as root, for whom ``chmod`` does not block writes. So
the checks are (a) an output path under a regular file (fails for root too), (b)
``os.access`` denying the folder (patched, as a read-only mount would), and (c) a real
``chmod 555`` folder, skipped when running as root.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from PIL import Image
from sfm_helpers import kermit_dir, leftovers, noise_images

from mvgnerf.errors import MvgnerfError
from mvgnerf.sfm import SfmConfig, run_sfm
from mvgnerf.sfm.inputs import read_photo_set


def _assert_nothing_written(out: Path) -> None:
    assert not out.exists()
    if out.parent.exists():
        assert leftovers(out.parent) == []


def test_missing_folder(tmp_path):
    out = tmp_path / "ws"
    with pytest.raises(MvgnerfError, match="does not exist"):
        run_sfm(SfmConfig(images=tmp_path / "nope", output=out, poses="estimate"))
    _assert_nothing_written(out)


def test_empty_folder(tmp_path):
    (tmp_path / "photos").mkdir()
    out = tmp_path / "ws"
    with pytest.raises(MvgnerfError, match="no photos") as err:
        run_sfm(SfmConfig(images=tmp_path / "photos", output=out))
    assert err.value.hint
    _assert_nothing_written(out)


def test_fewer_than_three_photos(tmp_path):
    photos = noise_images(tmp_path / "photos", 2)
    out = tmp_path / "ws"
    with pytest.raises(MvgnerfError, match="at least 3"):
        run_sfm(SfmConfig(images=photos, output=out))
    _assert_nothing_written(out)


def test_corrupt_files_are_skipped_with_a_warning(tmp_path, capsys):
    photos = noise_images(tmp_path / "photos", 3)
    (photos / "empty.jpg").write_bytes(b"")
    (photos / "text.png").write_text("not an image")
    good = (photos / "noise0.png").read_bytes()
    (photos / "cut.png").write_bytes(good[: len(good) // 2])
    found = read_photo_set(photos)
    assert found.names == ["noise0.png", "noise1.png", "noise2.png"]
    assert set(found.skipped) == {"empty.jpg", "text.png", "cut.png"}
    assert "empty" in found.skipped["empty.jpg"]
    err = capsys.readouterr().err
    assert err.count("warning: skipping") == 3


def test_too_few_readable_photos_counts_the_unreadable(tmp_path):
    photos = noise_images(tmp_path / "photos", 2)
    (photos / "bad.jpg").write_bytes(b"\xff\xd8\xff\xe0garbage")
    with pytest.raises(MvgnerfError, match=r"2 readable photo\(s\) \(1 more could not be read\)"):
        run_sfm(SfmConfig(images=photos, output=tmp_path / "ws"))


def test_unrelated_images_register_too_few(tmp_path, capsys):
    photos = noise_images(tmp_path / "photos", 3)
    out = tmp_path / "out" / "ws"
    with pytest.raises(MvgnerfError, match="only 0 of 3 photos") as err:
        run_sfm(SfmConfig(images=photos, output=out, max_image_size=320))
    assert "no geometrically verified match" in str(err.value)
    assert "overlap" in err.value.hint
    _assert_nothing_written(out)


def test_output_under_a_file(tmp_path):
    photos = noise_images(tmp_path / "photos", 3)
    (tmp_path / "file").write_text("x")
    out = tmp_path / "file" / "ws"
    with pytest.raises(MvgnerfError, match="is a file"):
        run_sfm(SfmConfig(images=photos, output=out))
    assert (tmp_path / "file").read_text() == "x"


def test_output_not_writable_by_permissions(tmp_path, monkeypatch):
    photos = noise_images(tmp_path / "photos", 3)
    locked = tmp_path / "locked"
    locked.mkdir()
    real_access = os.access
    monkeypatch.setattr(os, "access", lambda p, mode, **kw: False if Path(p) == locked else real_access(p, mode, **kw))
    with pytest.raises(MvgnerfError, match="cannot write"):
        run_sfm(SfmConfig(images=photos, output=locked / "ws"))
    assert list(locked.iterdir()) == []


ROOT = hasattr(os, "geteuid") and os.geteuid() == 0


@pytest.mark.skipif(ROOT, reason="root ignores chmod; covered by the two tests above")
def test_output_in_read_only_folder(tmp_path):
    photos = noise_images(tmp_path / "photos", 3)
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        with pytest.raises(MvgnerfError, match="cannot write"):
            run_sfm(SfmConfig(images=photos, output=locked / "ws"))
    finally:
        locked.chmod(0o755)


def test_photos_inside_output_are_refused(tmp_path):
    ws = tmp_path / "ws"
    photos = noise_images(ws / "photos", 3)
    with pytest.raises(MvgnerfError, match="inside --output"):
        run_sfm(SfmConfig(images=photos, output=ws, overwrite=True))
    assert len(list(photos.iterdir())) == 3


def test_non_workspace_folder_is_never_replaced(tmp_path):
    photos = noise_images(tmp_path / "photos", 3)
    other = tmp_path / "other"
    other.mkdir()
    (other / "precious.txt").write_text("keep")
    with pytest.raises(MvgnerfError, match="not an mvgnerf workspace"):
        run_sfm(SfmConfig(images=photos, output=other, overwrite=True))
    assert (other / "precious.txt").read_text() == "keep"


def test_known_poses_requested_but_absent(tmp_path):
    photos = noise_images(tmp_path / "photos", 3)
    with pytest.raises(MvgnerfError, match="no camera poses"):
        run_sfm(SfmConfig(images=photos, output=tmp_path / "ws", poses="known"))
    _assert_nothing_written(tmp_path / "ws")


@pytest.mark.parametrize(("field", "value"), [("test_fraction", 1.0), ("min_registered_fraction", 1.5)])
def test_invalid_fractions(tmp_path, field, value):
    photos = noise_images(tmp_path / "photos", 3)
    with pytest.raises(MvgnerfError, match=field.replace("_", "-")):
        run_sfm(SfmConfig(images=photos, output=tmp_path / "ws", **{field: value}))


def test_threshold_failure_keeps_previous_workspace(tmp_path):
    """A run that fails registration under --overwrite leaves the old workspace as it was."""
    src = kermit_dir()
    photos = tmp_path / "photos"
    photos.mkdir()
    for path in sorted(src.glob("*.jpg"))[:4]:
        with Image.open(path) as im:
            im.resize((160, 120)).save(photos / path.name)
    ws = tmp_path / "ws"
    ws.mkdir()
    (ws / "manifest.json").write_text('{"format": "mvgnerf-workspace", "version": 1, "stages": {}}\n')
    with pytest.raises(MvgnerfError, match="photos in"):
        run_sfm(SfmConfig(images=photos, output=ws, overwrite=True, min_registered=5))
    assert [p.name for p in ws.iterdir()] == ["manifest.json"]
    assert leftovers(tmp_path) == []


def test_vocabtree_without_a_tree_fails_before_any_work(tmp_path):
    """pycolmap would try to download a tree and abort the process when offline."""
    photos = noise_images(tmp_path / "photos", 3)
    with pytest.raises(MvgnerfError, match="needs --vocab-tree") as err:
        run_sfm(SfmConfig(images=photos, output=tmp_path / "ws", matcher="vocabtree"))
    assert "exhaustive" in err.value.hint
    with pytest.raises(MvgnerfError, match="does not exist"):
        run_sfm(SfmConfig(images=photos, output=tmp_path / "ws", matcher="vocabtree", vocab_tree=tmp_path / "no.bin"))
    _assert_nothing_written(tmp_path / "ws")
