"""The `mvgnerf` command as a user runs it: a subprocess, its exit status and its output."""

import os
import re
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


def test_help_into_a_closed_pipe_exits_quietly():
    # `mvgnerf train --help | head -1`: the reader goes away after one line
    proc = subprocess.Popen([sys.executable, "-m", "mvgnerf.cli", "train", "--help"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, env={**os.environ, "COLUMNS": "80"})
    first = proc.stdout.readline()
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) in (0, 141), err
    assert first.startswith(b"usage: mvgnerf train") and "Traceback" not in err and "BrokenPipe" not in err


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


# `mvgnerf train --help`'s flags as they were before `mvgnerf compare` nested the training
# options (`--train.steps`, ...): splitting them off TrainConfig must not change them
TRAIN_FLAGS = {
    "-h", "--help", "--preset", "--method", "--field", "--run-name", "--steps", "--max-minutes", "--clock",
    "--batch-rays", "--target-samples", "--max-batch-rays", "--lr", "--lr-final", "--lambda-geom", "--lambda-dist",
    "--huber-delta-depth", "--huber-delta-normal", "--normals", "--normal-step", "--normal-points", "--bound",
    "--background", "--samples", "--log2-table", "--occ-update-every", "--occ-update-fraction", "--eval-every",
    "--eval-views", "--eval-downscale", "--checkpoint-every", "--checkpoint-minutes", "--log-every", "--seed",
    "--resume", "--no-resume", "--overwrite", "--no-overwrite", "--device", "--threads", "--progress",
    "--no-progress", "--nproc",
} | {"--occ-prior-steps", "--lambda-eikonal", "--sdf-beta", "--lambda-free", "--free-margin",
     "--occ-hold-steps"}  # added since, nested in compare like the rest
# those a comparison sets per method (or for all its stages) itself, which it does not nest
TRAIN_ONLY = {"-h", "--help", "--preset", "--method", "--run-name", "--resume", "--no-resume", "--overwrite",
              "--no-overwrite", "--device", "--nproc"}
COMPARE_OWN = {"-h", "--help", "--preset", "--methods", "--baseline", "--no-baseline", "--from-renders", "--mesh-resolution", "--threshold",
               "--gt", "--fscore-tau", "--figure-views", "--lpips", "--no-lpips", "--output", "--overwrite",
               "--no-overwrite", "--device"}


def help_of(command: str) -> str:
    out = subprocess.run([sys.executable, "-m", "mvgnerf.cli", command, "--help"], capture_output=True, text=True,
                         timeout=300, env={**os.environ, "COLUMNS": "200"})
    assert out.returncode == 0, out.stderr
    return out.stdout


def help_flags(text: str) -> set[str]:
    """The flags that ``--help`` defines (a line of its box that starts with them)."""
    lines = (re.match(r"│ (-[-\w.]+(?:, -[-\w.]+)*)", line) for line in text.splitlines())
    return {flag for m in lines if m for flag in m.group(1).split(", ")}


def field_docstrings(cls) -> dict[str, str]:
    """Each dataclass field's docstring, from the classes that declare them."""
    import ast
    import inspect

    docs = {}
    for base in cls.__mro__[::-1]:
        if "__dataclass_fields__" not in vars(base):
            continue
        body = ast.parse(inspect.getsource(base)).body[0].body
        docs.update({a.target.id: b.value.value for a, b in zip(body, body[1:]) if isinstance(a, ast.AnnAssign)
                     and isinstance(b, ast.Expr) and isinstance(b.value, ast.Constant)})
    return docs


def test_train_help_is_unchanged_and_compare_nests_the_training_options():
    import dataclasses

    from mvgnerf.nerf.train import TrainConfig

    train = help_of("train")
    assert help_flags(train) == TRAIN_FLAGS
    text = " ".join(train.replace("│", " ").split())  # unwrapped
    docs = field_docstrings(TrainConfig)
    assert set(docs) == {f.name for f in dataclasses.fields(TrainConfig)}
    for name, doc in docs.items():
        assert " ".join(doc.split()) in text, name
    compare = help_of("compare")
    assert "--train.steps INT" in compare and "--train.max-minutes FLOAT" in compare
    assert help_flags(compare) == COMPARE_OWN | {"--train." + f[2:] for f in TRAIN_FLAGS - TRAIN_ONLY}
