"""The HTML report: mesh simplification, self-containedness, and the page in headless Chromium."""

import base64
import json
import os
import re
import shutil
import subprocess

import numpy as np
import pytest
import trimesh

from mvgnerf.data.images import write_png
from mvgnerf.report.html import cluster_vertices, simplify, write_report, write_run_report


def _results():
    return {"title": "t", "methods": [
        {"name": "nerf", "label": "NeRF", "kind": "nerf", "psnr": 20.0, "chamfer": 2e-3, "fscore": 0.5},
        {"name": "mvg-nerf", "label": "MVG-NeRF", "kind": "nerf", "psnr": 20.1, "chamfer": 1e-3, "fscore": 0.7,
         "per_class": {"shiny": {"precision": 0.9, "recall": 0.4}}},
    ], "claim": {"holds": True, "checks": [{"id": "x", "holds": True, "text": "a check"}]}, "notes": ["a note"]}


def test_vertex_clustering_merges_within_cells_and_drops_collapsed_faces():
    v = np.array([[0, 0, 0], [0.01, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    v2, f2, inv = cluster_vertices(v, f, cells=4)
    assert len(v2) == 3 and inv[0] == inv[1]
    np.testing.assert_allclose(v2[inv[0]], [0.005, 0, 0])
    assert len(f2) == 1  # the first face collapsed to a segment


def test_simplify_respects_the_face_budget_and_keeps_the_shape():
    sphere = trimesh.creation.icosphere(subdivisions=5)  # 20480 faces
    v, f, _ = simplify(sphere, max_faces=3000)
    assert 0 < len(f) <= 3000
    r = np.linalg.norm(v, axis=1)
    assert np.all(np.abs(r - 1.0) < 0.05)


def _report(tmp_path):
    png = tmp_path / "fig.png"
    write_png(png, np.linspace(0, 1, 24 * 32 * 3).reshape(24, 32, 3))
    sphere = trimesh.creation.icosphere(subdivisions=3)
    R = np.eye(3)
    cam_from_world = np.hstack([R, np.array([[0.0], [0.0], [4.0]])])  # sphere 4 units in front
    out = tmp_path / "report.html"
    write_report(out, _results(), [("A figure", png, "caption")], [("sphere", sphere)], view=(cam_from_world, np.zeros(3)))
    return out, sphere


def test_report_is_self_contained_and_embeds_table_figures_and_meshes(tmp_path):
    out, sphere = _report(tmp_path)
    page = out.read_text()
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", page), "the page must not fetch anything"
    assert "MVG-NeRF" in page and "a check" in page and "a note" in page
    assert "By object class" in page and "0.900 / 0.400" in page
    assert "data:image/png;base64," in page
    payload = json.loads(re.search(r'<script type="application/json" id="mesh-data">(.*?)</script>', page, re.S).group(1))
    assert payload[0]["name"] == "sphere" and payload[0]["num_faces"] == len(sphere.faces)
    pos = np.frombuffer(base64.b64decode(payload[0]["positions"]), dtype=np.float32).reshape(-1, 3)
    np.testing.assert_allclose(pos, sphere.vertices, atol=1e-6)
    idx = np.frombuffer(base64.b64decode(payload[0]["indices"]), dtype=np.uint32).reshape(-1, 3)
    np.testing.assert_array_equal(idx, sphere.faces)


def _chromium() -> str | None:
    for name in (os.environ.get("MVGNERF_CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _dump_dom(exe: str, tmp_path, page) -> str:
    """The page's DOM after headless Chromium ran its scripts (software WebGL)."""
    cmd = [exe, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
           "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
           f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=10000", "--dump-dom", page.as_uri()]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120).stdout


def test_report_opens_in_headless_chromium_and_the_viewer_draws(tmp_path):
    exe = _chromium()
    if exe is None:
        pytest.skip("no Chromium found (CI installs it: scripts/install_system_packages.sh)")
    out, _ = _report(tmp_path)
    dom = _dump_dom(exe, tmp_path, out)
    body = re.search(r"<body[^>]*>", dom).group(0)
    assert 'data-viewer="ready"' in body, body
    drawn = int(re.search(r'data-drawn-pixels="(\d+)"', body).group(1))
    # a unit sphere 4 units away, vertical field of view 0.8 rad on a 720x540 canvas: a disc
    # of radius tan(asin(1/4)) / tan(0.4) * 270 px
    radius = np.tan(np.arcsin(0.25)) / np.tan(0.4) * 270
    assert drawn == pytest.approx(np.pi * radius**2, rel=0.05)
    assert "Drag to orbit" in dom
    assert "<td>MVG-NeRF</td>" in dom


def _run_report(tmp_path):
    png = tmp_path / "orbit.png"
    write_png(png, np.linspace(0, 1, 24 * 32 * 3).reshape(24, 32, 3))
    sphere = trimesh.creation.icosphere(subdivisions=3)
    cam_from_world = np.hstack([np.eye(3), np.array([[0.0], [0.0], [4.0]])])
    summary = {"title": "photos", "subtitle": "from photos/", "facts": [("photos registered", 11)],
               "views": [("view_003", "24.51", "0.812")], "timings": [("mvs", "40 s", "38 s"), ("train", "600 s", "612 s")],
               "notes": ["a note"], "settings": {"method": "mvg-nerf"}}
    out = tmp_path / "report.html"
    write_run_report(out, summary, [("An orbit", png, "caption")], [("mvg-nerf", sphere)], view=(cam_from_world, np.zeros(3)))
    return out


def test_run_report_holds_the_summary_scores_timings_figures_and_mesh(tmp_path):
    page = _run_report(tmp_path).read_text()
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", page), "the page must not fetch anything"
    assert "<title>mvgnerf run: photos</title>" in page and "<h3>An orbit</h3>" in page
    assert "<td>view_003</td><td>24.51</td><td>0.812</td>" in page
    assert "<td>train</td><td>600 s</td><td>612 s</td>" in page and "a note" in page
    payload = json.loads(re.search(r'<script type="application/json" id="mesh-data">(.*?)</script>', page, re.S).group(1))
    assert payload[0]["name"] == "mvg-nerf"


def test_run_report_opens_in_headless_chromium_and_the_viewer_draws(tmp_path):
    exe = _chromium()
    if exe is None:
        pytest.skip("no Chromium found (CI installs it: scripts/install_system_packages.sh)")
    dom = _dump_dom(exe, tmp_path, _run_report(tmp_path))
    body = re.search(r"<body[^>]*>", dom).group(0)
    assert 'data-viewer="ready"' in body, body
    drawn = int(re.search(r'data-drawn-pixels="(\d+)"', body).group(1))
    radius = np.tan(np.arcsin(0.25)) / np.tan(0.4) * 270  # as in the comparison's page: the same viewer
    assert drawn == pytest.approx(np.pi * radius**2, rel=0.05)
    assert "<td>view_003</td>" in dom


def test_comparison_report_shows_each_stage_estimated_and_actual():
    from mvgnerf.report.html import _plan_html

    plan = {"estimates": [{"stage": "mvs", "seconds": 40.0, "basis": ""}, {"stage": "colmap-poisson", "seconds": None,
                                                                          "basis": ""}],
            "actual_seconds": {"mvs": 80.0, "colmap-poisson": 12.0}}
    text = _plan_html(plan)
    assert "<td>mvs</td><td>40 s</td><td>80 s</td><td>2.00</td>" in text.replace("\n", "")
    assert "<td>colmap-poisson</td><td>-</td><td>12 s</td><td>-</td>" in text.replace("\n", "")
    assert _plan_html(None) == ""
