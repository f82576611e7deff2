"""Orchestration: ``demo`` (and later ``run`` and ``compare``) chain the stages.

This is the only module that calls more than one stage; stages never import each
other, they talk through the workspace.

The demo renders the built-in scene, then:

* runs SfM on its photos alone (``OUTPUT/sfm``) and measures the poses against the
  exact cameras;
* runs MVS, confidence, NeRF training and meshing on the scene workspace itself, whose
  cameras are exact, so depth, normals and meshes compare with the ground truth in one
  frame without an alignment step.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Literal

import tyro

from mvgnerf.errors import MvgnerfError
from mvgnerf.scenes.synthetic import SceneConfig, generate_scene


@dataclass
class DemoConfig:
    """Generate the built-in scene and run every stage that is built on it."""

    output: Annotated[Path, tyro.conf.arg(aliases=("-o",))] = Path("mvgnerf-demo")
    """Folder for the demo's workspaces (OUTPUT/scene, OUTPUT/sfm) and results."""
    preset: Literal["object", "truck"] = "object"
    """Built-in scene to generate (see `mvgnerf scene --help`)."""
    quick: bool = False
    """A smaller, faster run: 20 views at 200x150 and a quarter of the training time."""
    train_minutes: float = 4.0
    """Wall-clock budget of the NeRF training (the --quick run uses a quarter of it)."""
    overwrite: bool = True
    """Replace the results of an earlier demo in --output."""

    def scene_config(self) -> SceneConfig:
        size = {"num_views": 20, "width": 200, "height": 150} if self.quick else {}
        return SceneConfig(output=self.output / "scene", preset=self.preset, overwrite=self.overwrite, **size)


def _step(number: int, title: str) -> float:
    print(f"\n[{number}] {title}", flush=True)
    return time.perf_counter()


def run_demo(config: DemoConfig) -> int:
    from mvgnerf.confidence import ConfidenceConfig, run_confidence
    from mvgnerf.eval.geometry import EvalMeshConfig, run_eval_mesh
    from mvgnerf.eval.poses import EvalPosesConfig, run_eval_poses
    from mvgnerf.mesh import MeshConfig, run_mesh
    from mvgnerf.mvs import MvsConfig, run_mvs
    from mvgnerf.nerf import TrainConfig, run_train
    from mvgnerf.sfm import SfmConfig, run_sfm

    start = time.perf_counter()
    timings: dict[str, float] = {}
    scene_cfg = config.scene_config()

    t = _step(1, f"scene: rendering the built-in '{scene_cfg.preset}' scene into {scene_cfg.output}")
    ws = generate_scene(scene_cfg)
    timings["scene"] = time.perf_counter() - t

    t = _step(2, "sfm: COLMAP (pycolmap) on the rendered photos alone, then poses against the exact cameras")
    sfm_ws = config.output / "sfm"
    try:
        run_sfm(SfmConfig(images=ws.images_dir, output=sfm_ws, poses="estimate", overwrite=config.overwrite))
        run_eval_poses(EvalPosesConfig(workspace=sfm_ws, reference=ws.gt_dir / "sparse"))
    except MvgnerfError as exc:  # later steps use the exact cameras, so the demo goes on
        print(f"    sfm did not succeed on these photos: {exc}")
    timings["sfm"] = time.perf_counter() - t

    t = _step(3, "mvs: PatchMatch depth and normal maps of the training views (exact cameras)")
    run_mvs(MvsConfig(workspace=ws.root, fuse=True, overwrite=config.overwrite))
    timings["mvs"] = time.perf_counter() - t

    t = _step(4, "confidence: forward-backward reprojection confidence")
    run_confidence(ConfidenceConfig(workspace=ws.root, overwrite=config.overwrite))
    timings["confidence"] = time.perf_counter() - t

    minutes = config.train_minutes / (4.0 if config.quick else 1.0)
    t = _step(5, f"train: mvg-nerf with the fast field for {minutes:g} min")
    run_train(TrainConfig(workspace=ws.root, method="mvg-nerf", field="fast", run_name="mvg-nerf",
                          steps=10**7, max_minutes=minutes))
    timings["train"] = time.perf_counter() - t

    t = _step(6, "mesh: marching cubes on the trained density, evaluated against the exact surface")
    mesh_path = ws.root / "mesh" / "mvg-nerf.ply"
    run_mesh(MeshConfig(workspace=ws.root, run="mvg-nerf", threshold="auto", output=mesh_path))
    run_eval_mesh(EvalMeshConfig(mesh=mesh_path, gt=ws.gt_dir / "points.ply", workspace=ws.root,
                                 output=ws.root / "eval" / "mesh-mvg-nerf.json"))
    timings["mesh"] = time.perf_counter() - t

    total = time.perf_counter() - start
    summary = {"seconds": {k: round(v, 1) for k, v in timings.items()}, "total_seconds": round(total, 1)}
    (config.output / "demo.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(
        f"\nDemo finished in {total:.0f} s ({', '.join(f'{k} {v:.0f} s' for k, v in timings.items())}).\n"
        f"  scene workspace: {ws.root.resolve()}\n  SfM workspace:   {sfm_ws.resolve()}\n"
        f"  mesh:            {mesh_path.resolve()}\n  timings:         {(config.output / 'demo.json').resolve()}\n"
        "Not built yet: `mvgnerf compare` (the side-by-side table and HTML report)."
    )
    return 0
