"""Orchestration: ``demo`` (and later ``run`` and ``compare``) chain the stages.

This is the only module that calls more than one stage; stages never import each
other, they talk through the workspace.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from mvgnerf.scenes.synthetic import SceneConfig, generate_scene


@dataclass
class DemoConfig:
    """Generate the built-in scene and run every stage that is built on it."""

    output: Annotated[Path, tyro.conf.arg(aliases=("-o",))] = Path("mvgnerf-demo")
    """Folder for the demo's workspaces and report (the scene goes to OUTPUT/scene)."""
    preset: Literal["object", "truck"] = "object"
    """Built-in scene to generate (see `mvgnerf scene --help`)."""
    quick: bool = False
    """A smaller, faster run: 12 views at 160x120."""
    overwrite: bool = True
    """Replace the results of an earlier demo in --output."""

    def scene_config(self) -> SceneConfig:
        size = {"num_views": 12, "width": 160, "height": 120} if self.quick else {}
        return SceneConfig(output=self.output / "scene", preset=self.preset, overwrite=self.overwrite, **size)


def run_demo(config: DemoConfig) -> int:
    start = time.perf_counter()
    scene_cfg = config.scene_config()
    print(f"[1] scene: rendering the built-in '{scene_cfg.preset}' scene into {scene_cfg.output}")
    ws = generate_scene(scene_cfg)
    entry = ws.stage("scene")
    print(f"    {entry['counts']['views']} views, {entry['counts']['gt_points']} ground-truth points, {entry['seconds']:.1f} s")
    print(
        "\nNot built yet in this version: sfm, mvs, confidence, train, mesh, eval, compare.\n"
        f"Demo finished in {time.perf_counter() - start:.1f} s. Workspace: {ws.root.resolve()}\n"
        f"  images: {ws.images_dir.resolve()}\n  ground truth: {ws.gt_dir.resolve()}\n"
        f"  manifest: {ws.manifest_path.resolve()}"
    )
    return 0
