"""``mvgnerf compare`` end to end on a tiny scene, checked against independent computations."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from mvgnerf.data.images import read_image
from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError
from mvgnerf.nerf.train import TrainOptions
from mvgnerf.compare import CompareConfig, run_compare


@pytest.fixture(scope="module")
def compared(tmp_path_factory):
    """An 8-view 96x72 scene compared with nerf, mvg-nerf and the baseline (real MVS priors)."""
    from mvgnerf.scenes.synthetic import SceneConfig, generate_scene

    root = tmp_path_factory.mktemp("compare") / "ws"
    generate_scene(SceneConfig(output=root, num_views=8, width=96, height=72, supersample=1, num_gt_points=3000,
                               num_sparse_points=300, test_fraction=0.2))
    cfg = CompareConfig(workspace=root, methods=("nerf", "mvg-nerf"),
                        train=TrainOptions(max_minutes=0.0, steps=120, target_samples=16384, progress=False, threads=1),
                        mesh_resolution=32, threshold="auto", lpips=False, figure_views=1)
    assert run_compare(cfg) == 0
    return root, cfg


def test_compare_writes_table_results_figures_and_report(compared):
    root, _ = compared
    out = root / "compare"
    results = json.loads((out / "results.json").read_text())
    assert [m["name"] for m in results["methods"]] == ["nerf", "mvg-nerf", "colmap-poisson", "mvg-nerf+renders"]
    for m in results["methods"][:2]:
        for key in ("psnr", "ssim", "chamfer", "fscore", "depth_mae", "normal_deg", "train_seconds", "threshold"):
            assert m[key] is not None and np.isfinite(m[key]), (m["name"], key)
        assert m["lpips"] is None and m["lpips_status"]["available"] is False
        assert (out / m["mesh"]).is_file()
    base = results["methods"][2]
    # the COLMAP fusion + Poisson row is a result, not an optional one
    assert "error" not in base and np.isfinite(base["chamfer"]) and np.isfinite(base["fscore"])
    assert (out / base["mesh"]).is_file()
    assert base.get("psnr") is None  # a mesh has no image metrics
    assert {c["id"] for c in results["claim"]["checks"]} >= {"lowest_chamfer", "chamfer_20pct_below_nerf", "psnr_within_half_db"}
    # the nested training options reached every NeRF's training, and the results record them
    assert results["settings"]["train"]["steps"] == 120 and [m["steps"] for m in results["methods"][:2]] == [120, 120]
    for m in results["methods"][:2]:  # the paper's equation: the sum of both directions
        assert m["chamfer"] == pytest.approx(m["chamfer_gt_to_mesh"] + m["chamfer_mesh_to_gt"])
        assert m["chamfer_mean"] == pytest.approx(m["chamfer"] / 2)
    md = (out / "table.md").read_text().strip().splitlines()
    assert md[6] == ""  # the table (4 rows), then its caption, then the per-class table
    assert md[7].startswith("Protocol: mvgnerf's defaults, beyond the paper") and "builtin PatchMatch" in md[7]
    assert "+renders rows: TSDF fusion" in md[7]
    assert results["protocol"] == md[7]
    assert any(line.startswith("| method | textured P / R") for line in md)
    assert (out / "table.csv").read_text().splitlines()[0].startswith("method,psnr,ssim,lpips,chamfer")
    for fig in results["figures"]:
        assert (out / fig["path"]).is_file()
    assert {f["path"] for f in results["figures"]} >= {"figures/priors.png", "figures/meshes.png"}
    page = (out / "report.html").read_text()
    assert "MVG-NeRF" in page and 'id="viewer"' in page and "By object class" in page
    assert Workspace(root).stage("compare")["outputs"]["report"] == "compare/report.html"


def test_compare_scores_per_object_class_and_meshes_mvg_nerf_from_its_renders(compared):
    root, _ = compared
    out = root / "compare"
    results = json.loads((out / "results.json").read_text())
    by = {m["name"]: m for m in results["methods"]}
    manifest = json.loads((root / "manifest.json").read_text())
    tags = {t for o in manifest["scene"]["objects"].values() for t in o["tags"]}
    for name in ("nerf", "mvg-nerf", "mvg-nerf+renders"):
        per_class = by[name]["per_class"]
        assert "textured" in per_class and set(per_class) - {"textured"} <= tags
        # every GT point belongs to one class: the classes' recalls average to the overall recall
        n = sum(c["num_gt_points"] for c in per_class.values())
        assert sum(c["recall"] * c["num_gt_points"] for c in per_class.values()) / n == pytest.approx(by[name]["recall"])
    row = by["mvg-nerf+renders"]
    assert row["kind"] == "from-renders" and row["parent"] == "mvg-nerf" and "beyond the paper" in row["label"]
    assert row.get("psnr") is None  # the same field: its image metrics are mvg-nerf's row's
    assert row["train_seconds"] == by["mvg-nerf"]["train_seconds"] and (out / row["mesh"]).is_file()
    assert np.isfinite(row["chamfer"]) and 0 < row["fscore"] <= 1
    assert len(list((root / by["mvg-nerf"]["run"] / "renders" / "train").glob("*_depth.bin"))) == len(Workspace(root).split().train)


def test_compare_psnr_matches_the_rendered_pngs(compared):
    root, _ = compared
    results = json.loads((root / "compare" / "results.json").read_text())
    ws = Workspace(root)
    for m in results["methods"][:2]:
        psnrs = []
        for name in ws.split().test:
            pred = read_image(root / m["run"] / "renders" / "test" / f"{name.rsplit('.', 1)[0]}_rgb.png")
            gt = read_image(ws.images_dir / name)
            psnrs.append(-10 * np.log10(np.mean((pred.astype(np.float64) - gt) ** 2)))
        assert m["psnr"] == pytest.approx(np.mean(psnrs), abs=1e-6)


def test_compare_rerun_reuses_finished_methods(compared):
    root, cfg = compared
    ckpt = root / "nerf" / "nerf" / "checkpoint.pt"
    before = ckpt.stat().st_mtime_ns
    cached = (root / "compare" / "methods" / "nerf.json").read_text()
    assert run_compare(cfg) == 0
    assert ckpt.stat().st_mtime_ns == before
    assert (root / "compare" / "methods" / "nerf.json").read_text() == cached


def test_an_empty_nerf_mesh_is_reported_not_fatal(compared, tmp_path):
    root, cfg = compared
    from dataclasses import replace

    out = tmp_path / "cmp"
    assert run_compare(replace(cfg, methods=("nerf",), baseline=False, threshold=1e9, output=out)) == 0
    nerf = json.loads((out / "results.json").read_text())["methods"][0]
    assert "no mesh" in nerf["error"] and nerf.get("chamfer") is None
    assert np.isfinite(nerf["psnr"])  # the images are still scored
    assert "no mesh" in (out / "report.html").read_text()


def test_compare_refuses_bad_requests(compared, tmp_path):
    root, cfg = compared
    with pytest.raises(MvgnerfError, match="twice"):
        run_compare(CompareConfig(workspace=root, methods=("nerf", "nerf")))
    with pytest.raises(MvgnerfError, match="--from-renders names nerf-depth"):
        run_compare(CompareConfig(workspace=root, methods=("nerf",), from_renders=("nerf-depth",)))
    with pytest.raises(MvgnerfError, match="nothing to compare"):
        run_compare(CompareConfig(workspace=root, methods=(), baseline=False))
    with pytest.raises(MvgnerfError):
        run_compare(CompareConfig(workspace=tmp_path / "missing"))
    with pytest.raises(MvgnerfError, match="--train.max-minutes and --train.steps must not be negative"):
        run_compare(CompareConfig(workspace=root).with_train(max_minutes=0.0, steps=-1))
    # a workspace whose split has no test view
    copy = tmp_path / "ws"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns("nerf", "compare"))
    ws = Workspace(copy)
    split = ws.split()
    ws.update(split={**split.to_dict(), "train": list(split.train) + list(split.test), "test": []})
    with pytest.raises(MvgnerfError, match="no test views"):
        run_compare(CompareConfig(workspace=copy))
