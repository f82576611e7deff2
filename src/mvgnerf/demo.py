"""``mvgnerf demo``: the built-in scene rendered, then ``mvgnerf compare`` on it.

Its scene workspace has exact cameras, so depth, normals and meshes compare with the
ground truth in one frame without an alignment step; ``--sfm`` also runs SfM on the
photos alone and measures the poses against the exact cameras.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Annotated

import tyro

from mvgnerf.data.atomic import atomic_write_text
from mvgnerf.errors import MvgnerfError
from mvgnerf.scenes.synthetic import SceneConfig, generate_scene
from mvgnerf.scenes.objects import PresetName
from mvgnerf.compare import CompareConfig, run_compare


@dataclass
class DemoConfig:
    """Generate the built-in scene and run the whole comparison on it (`mvgnerf compare`), with its report."""

    output: Annotated[Path, tyro.conf.arg(aliases=("-o",))] = Path("mvgnerf-demo")
    """Folder for the demo's workspaces (OUTPUT/scene, and OUTPUT/sfm with --sfm)."""
    preset: PresetName = "object"
    """Built-in scene to generate (see `mvgnerf scene --help`)."""
    quick: bool = False
    """A run of about three minutes: 20 views at 200x150, 20 s of training per method, meshes at 128^3 at each method's auto threshold."""
    train_minutes: float = 2.0
    """Training budget of each NeRF variant in minutes (ignored with --quick); the default keeps the demo under 15 minutes on 2 cores."""
    sfm: bool = False
    """Also run SfM on the rendered photos alone and measure its poses against the exact cameras."""
    overwrite: bool = True
    """Replace the results of an earlier demo in --output."""

    def scene_config(self) -> SceneConfig:
        size = {"num_views": 20, "width": 200, "height": 150} if self.quick else {}
        return SceneConfig(output=self.output / "scene", preset=self.preset, overwrite=self.overwrite, **size)

    def compare_config(self, workspace: Path) -> CompareConfig:
        """`mvgnerf compare` at its defaults but for the demo's budget (its one training
        option, mapped into the comparison's training here) and the --quick sizes."""
        cfg = CompareConfig(workspace=workspace, overwrite=self.overwrite)
        cfg = cfg.with_train(max_minutes=1.0 / 3.0 if self.quick else self.train_minutes)
        if self.quick:
            # 20 s of training rarely reaches the paper's tau anywhere: mesh each method at its own level
            cfg = replace(cfg, mesh_resolution=128, threshold="auto", figure_views=1)
        return cfg


def _step(number: int, title: str) -> float:
    print(f"\n[{number}] {title}", flush=True)
    return time.perf_counter()


def run_demo(config: DemoConfig) -> int:
    start = time.perf_counter()
    timings: dict[str, float] = {}
    scene_cfg = config.scene_config()

    t = _step(1, f"scene: rendering the built-in '{scene_cfg.preset}' scene into {scene_cfg.output}")
    ws = generate_scene(scene_cfg)
    timings["scene"] = time.perf_counter() - t

    if config.sfm:
        from mvgnerf.eval.poses import EvalPosesConfig, run_eval_poses
        from mvgnerf.sfm import SfmConfig, run_sfm

        t = _step(2, "sfm: COLMAP (pycolmap) on the rendered photos alone, then poses against the exact cameras")
        try:
            run_sfm(SfmConfig(images=ws.images_dir, output=config.output / "sfm", poses="estimate", overwrite=config.overwrite))
            run_eval_poses(EvalPosesConfig(workspace=config.output / "sfm", reference=ws.gt_dir / "sparse"))
        except MvgnerfError as exc:  # the comparison uses the exact cameras, so the demo goes on
            print(f"    sfm did not succeed on these photos: {exc}")
        timings["sfm"] = time.perf_counter() - t

    compare = config.compare_config(ws.root)
    if config.overwrite and compare.output_dir().exists():
        shutil.rmtree(compare.output_dir())
    t = _step(3 if config.sfm else 2, "compare: MVS priors, nerf / nerf-depth / mvg-nerf, COLMAP fusion + Poisson, report")
    run_compare(compare)
    timings["compare"] = time.perf_counter() - t

    total = time.perf_counter() - start
    report = compare.output_dir() / "report.html"
    summary = {"seconds": {k: round(v, 1) for k, v in timings.items()}, "total_seconds": round(total, 1),
               "report": str(report.resolve()), "quick": config.quick, "preset": config.preset}
    atomic_write_text(config.output / "demo.json", json.dumps(summary, indent=2) + "\n")
    print(
        f"\nDemo finished in {total:.0f} s ({', '.join(f'{k} {v:.0f} s' for k, v in timings.items())}).\n"
        f"  report:          {report.resolve()}\n"
        f"  Table 1:         {(compare.output_dir() / 'table.md').resolve()}\n"
        f"  scene workspace: {ws.root.resolve()}"
    )
    return 0
