import pytest

from mvgnerf.data.atomic import DiskFullError, atomic_directory, atomic_path, atomic_write_text


def test_failed_file_write_keeps_previous_file_and_leaves_no_temp(tmp_path):
    target = tmp_path / "out.json"
    atomic_write_text(target, "old")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("interrupted")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.json"]


def test_directory_is_swapped_in_only_when_complete(tmp_path):
    target = tmp_path / "ws"
    with atomic_directory(target) as tmp:
        (tmp / "a.txt").write_text("1")
    assert (target / "a.txt").read_text() == "1"
    with pytest.raises(KeyboardInterrupt):
        with atomic_directory(target) as tmp:
            (tmp / "b.txt").write_text("2")
            raise KeyboardInterrupt
    assert sorted(p.name for p in target.iterdir()) == ["a.txt"]
    with atomic_directory(target) as tmp:
        (tmp / "c.txt").write_text("3")
    assert sorted(p.name for p in target.iterdir()) == ["c.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["ws"]


def test_outputs_get_ordinary_permissions(tmp_path):
    import os
    import stat

    mask = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "f.txt", "x")
        with atomic_directory(tmp_path / "d") as tmp:
            (tmp / "a").write_text("1")
    finally:
        os.umask(mask)
    assert stat.S_IMODE((tmp_path / "f.txt").stat().st_mode) == 0o644
    assert stat.S_IMODE((tmp_path / "d").stat().st_mode) == 0o755


def test_a_full_disk_is_a_clear_error_and_keeps_the_previous_file(tmp_path):
    """A writer that hits ENOSPC (a real one: /dev/full) inside atomic_path: the error
    names the file and the space, the previous file stays, no temporary is left."""
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    with pytest.raises(DiskFullError, match=r"no space left on the device writing .*out\.bin") as err:
        with atomic_path(target) as tmp:
            tmp.write_bytes(b"x" * 250_000)
            with open("/dev/full", "wb", buffering=0) as full:
                full.write(b"y")
    assert "more than the 0.25 MB written before it filled" in str(err.value) and "MB free there" in str(err.value)
    assert "earlier outputs are intact" in err.value.hint
    assert target.read_bytes() == b"old" and sorted(p.name for p in tmp_path.iterdir()) == ["out.bin"]
    with pytest.raises(DiskFullError, match="in_dir"):
        with atomic_directory(tmp_path / "in_dir") as d:
            (d / "a").write_bytes(b"z" * 10)
            with open("/dev/full", "wb", buffering=0) as full:
                full.write(b"y")
    assert not (tmp_path / "in_dir").exists()


def test_a_full_disk_ends_the_command_with_a_message_not_a_traceback(tmp_path, monkeypatch, capsys):
    from mvgnerf import cli
    from mvgnerf.scenes import synthetic

    def full(config):
        with atomic_path(tmp_path / "ws" / "manifest.json") as tmp, open("/dev/full", "wb", buffering=0) as f:
            f.write(b"{}")

    monkeypatch.setattr(synthetic, "run_scene", full)
    assert cli.main(["scene", "-o", str(tmp_path / "ws")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: no space left on the device writing") and "Traceback" not in err
