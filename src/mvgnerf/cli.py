"""The ``mvgnerf`` command: one subcommand per stage.

Each subcommand is a config dataclass (every field documented; tyro builds ``--help``
from the docstrings) and a function that takes it. The modules are imported lazily so
that ``mvgnerf --help`` is fast. User mistakes (:class:`MvgnerfError`) print a message
and a hint, never a traceback.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import sys
from dataclasses import dataclass

from pathlib import Path

from mvgnerf import presets
from mvgnerf.data.lock import workspace_lock
from mvgnerf.errors import MvgnerfError

EXIT_USER_ERROR = 2
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, what a shell reports for a reader that went away


@dataclass(frozen=True)
class Command:
    summary: str
    target: str | None  # "module:ConfigClass:function"; None for a group of subcommands
    subcommands: dict[str, "Command"] | None = None  # e.g. `eval poses`
    writes: bool = True  # locks its workspace (or output) while it runs


COMMANDS: dict[str, Command] = {
    "scene": Command(
        "Render a built-in synthetic scene (or your mesh) with exact ground truth into a workspace.",
        "mvgnerf.scenes.synthetic:SceneConfig:run_scene",
    ),
    "sfm": Command(
        "Photos (or photos with known poses) to a calibrated, undistorted COLMAP workspace.",
        "mvgnerf.sfm:SfmConfig:run_sfm",
    ),
    "mvs": Command(
        "PatchMatch multi-view stereo: per-image depth and normal maps in stereo/.",
        "mvgnerf.mvs:MvsConfig:run_mvs",
    ),
    "confidence": Command(
        "Per-pixel confidence of the MVS depth from forward-backward reprojection error.",
        "mvgnerf.confidence:ConfidenceConfig:run_confidence",
    ),
    "train": Command(
        "Train a NeRF (nerf, nerf-depth or mvg-nerf) on the training split.",
        "mvgnerf.nerf:TrainConfig:run_train",
    ),
    "render": Command(
        "Render test views or a camera path from a trained NeRF: rgb, depth and normal.",
        "mvgnerf.nerf:RenderConfig:run_render",
    ),
    "mesh": Command(
        "Marching cubes on the trained density field, written as PLY in world units.",
        "mvgnerf.mesh:MeshConfig:run_mesh",
    ),
    "baseline": Command(
        "The classical baseline: COLMAP stereo fusion of the MVS maps, then Poisson meshing.",
        "mvgnerf.mesh:BaselineConfig:run_baseline",
    ),
    "eval": Command(
        "Evaluate poses, meshes or images against ground truth.",
        None,
        subcommands={
            "poses": Command(
                "Camera poses against a reference, after a Sim(3) alignment.",
                "mvgnerf.eval.poses:EvalPosesConfig:run_eval_poses", writes=False,
            ),
            "mesh": Command(
                "A mesh against ground-truth points or a mesh (Chamfer, accuracy, completeness, F-score).",
                "mvgnerf.eval.geometry:EvalMeshConfig:run_eval_mesh", writes=False,
            ),
            "images": Command(
                "Rendered images against ground truth (PSNR, SSIM, LPIPS).",
                "mvgnerf.eval.images:EvalImagesConfig:run_eval_images", writes=False,
            ),
        },
    ),
    "compare": Command(
        "The paper's Table 1 on a workspace: nerf, nerf-depth, mvg-nerf and COLMAP+Poisson, figures, HTML report.",
        "mvgnerf.compare:CompareConfig:run_compare",
    ),
    "run": Command(
        "Photos to a mesh: sfm, mvs, confidence, train, render and mesh in order (resumable).",
        "mvgnerf.run:RunConfig:run_all",
    ),
    "demo": Command(
        "Generate the built-in scene and run the whole comparison on it, with its HTML report.",
        "mvgnerf.demo:DemoConfig:run_demo",
    ),
}


def _usage(commands: dict[str, Command] = COMMANDS, prog: str = "mvgnerf") -> str:
    width = max(len(n) for n in commands)
    lines = [f"usage: {prog} COMMAND [OPTIONS]", ""]
    if prog == "mvgnerf":
        lines += [
            "Photos to camera poses, MVS depth/normal/confidence maps, a geometry-supervised",
            "NeRF (MVG-NeRF), meshes and an evaluation report.",
            "",
        ]
    lines.append("commands:")
    for name, cmd in commands.items():
        lines.append(f"  {name:<{width}}  {cmd.summary}")
    lines += ["", f"Run `{prog} COMMAND --help` for a command's options."]
    return "\n".join(lines)


def run_command(name: str, argv: list[str], commands: dict[str, Command] = COMMANDS, prog: str = "mvgnerf") -> int:
    """Parse ``argv`` for command ``name`` and run it; returns the exit status."""

    cmd = commands[name]
    if cmd.subcommands:
        sub_prog = f"{prog} {name}"
        if not argv or argv[0] in ("-h", "--help"):
            print(f"{cmd.summary}\n\n{_usage(cmd.subcommands, sub_prog)}")
            return 0 if argv else EXIT_USER_ERROR
        if argv[0] not in cmd.subcommands:
            print(f"error: unknown command '{sub_prog} {argv[0]}'\n\n{_usage(cmd.subcommands, sub_prog)}", file=sys.stderr)
            return EXIT_USER_ERROR
        return run_command(argv[0], argv[1:], cmd.subcommands, sub_prog)
    module_name, config_name, func_name = cmd.target.split(":")
    module = importlib.import_module(module_name)
    config_cls = getattr(module, config_name)
    config = presets.parse(config_cls, argv, f"{prog} {name}", cmd.summary)
    folder = _written_folder(config) if cmd.writes else None
    with workspace_lock(folder, f"mvgnerf {name}") if folder is not None else contextlib.nullcontext():
        result = getattr(module, func_name)(config)
    return result if isinstance(result, int) else 0


def _written_folder(config) -> Path | None:
    """The folder a command writes (its workspace or output), which it locks; None for
    the ranks of a data-parallel run but the first."""
    if int(os.environ.get("RANK", "0")) != 0:
        return None
    for field in ("workspace", "output"):
        value = getattr(config, field, None)
        if isinstance(value, Path):
            return value
    return None


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except BrokenPipeError:
        # `mvgnerf train --help | head`: the reader closed the pipe; Python would print
        # a traceback on the next flush, so point stdout at nothing and leave quietly
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_BROKEN_PIPE


def _main(argv: list[str] | None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not sys.stderr.isatty():
        # progress bars redirected to a file or a pipe: a line every 15 s, not every step
        # (tqdm reads this when it is first imported, which the stages do lazily)
        os.environ.setdefault("TQDM_MININTERVAL", "15")
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0 if argv else EXIT_USER_ERROR
    if argv[0] == "--version":
        from mvgnerf import __version__

        print(f"mvgnerf {__version__}")
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"error: unknown command '{name}'\n\n{_usage()}", file=sys.stderr)
        return EXIT_USER_ERROR
    try:
        return run_command(name, rest)
    except MvgnerfError as exc:
        print(f"error: {exc}", file=sys.stderr)
        if exc.hint:
            print(f"hint: {exc.hint}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print("interrupted: finished outputs are kept, partial ones were discarded", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
