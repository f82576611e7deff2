"""The `mvgnerf` command as a user runs it: a subprocess, its exit status and its output."""

import subprocess
import sys

import pytest

from mvgnerf.cli import COMMANDS, main

STAGES = ["scene", "sfm", "mvs", "confidence", "train", "render", "mesh", "baseline", "eval", "compare", "run", "demo"]


def mvgnerf(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "mvgnerf.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=300
    )


def test_help_lists_one_subcommand_per_stage():
    out = mvgnerf("--help")
    assert out.returncode == 0
    for name in STAGES:
        assert f"\n  {name} " in out.stdout
    assert list(COMMANDS) == STAGES


def run_in_process(capsys, *args):
    try:
        code = main(list(args))
    except SystemExit as exc:  # tyro exits after printing --help
        code = exc.code
    return code, capsys.readouterr()


@pytest.mark.parametrize("name", STAGES)
def test_every_subcommand_has_help(name, capsys):
    code, out = run_in_process(capsys, name, "--help")
    assert code == 0, out.err
    assert f"mvgnerf {name}" in out.out
    assert COMMANDS[name].summary.split()[0] in out.out
    for sub, cmd in (COMMANDS[name].subcommands or {}).items():
        code, out = run_in_process(capsys, name, sub, "--help")
        assert code == 0 and f"mvgnerf {name} {sub}" in out.out and cmd.summary.split()[0] in out.out


def test_every_registered_command_runs_something():
    assert all(c.target is not None or c.subcommands for c in COMMANDS.values())
    assert all(c.target is not None for c in COMMANDS.values() if c.subcommands for c in c.subcommands.values())


def test_user_errors_print_message_and_hint_without_traceback(tmp_path):
    (tmp_path / "file").write_text("x")
    out = mvgnerf("scene", "-o", str(tmp_path / "file"))
    assert out.returncode == 2
    assert "exists and is not a folder" in out.stderr and "Traceback" not in out.stderr
    out = mvgnerf("scene", "--mesh", str(tmp_path / "missing.obj"), "-o", str(tmp_path / "ws"))
    assert out.returncode == 2 and "does not exist" in out.stderr and "Traceback" not in out.stderr
    out = mvgnerf("nonsense")
    assert out.returncode == 2 and "unknown command" in out.stderr


def test_scene_command_writes_a_workspace(tmp_path):
    out = mvgnerf("scene", "-o", str(tmp_path / "ws"), "--num-views", "3", "--width", "32", "--height", "24",
                  "--num-gt-points", "2000", "--supersample", "1")
    assert out.returncode == 0, out.stderr
    assert "wrote" in out.stdout and (tmp_path / "ws" / "manifest.json").exists()


def test_progress_bars_are_sparse_when_not_on_a_terminal(tmp_path):
    """Redirected, a bar prints at most every 15 s (its first and last state here),
    instead of once per item."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "mvgnerf", "scene", "-o", str(tmp_path / "ws"), "--num-views", "12",
                          "--width", "64", "--height", "48", "--num-gt-points", "2000"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert 1 <= out.stderr.count("rendering views:") <= 3, out.stderr
