"""SfM pose accuracy and step times on the built-in synthetic scenes (exact cameras)."""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import record, table  # noqa: E402

from mvgnerf.data.colmap import read_model  # noqa: E402
from mvgnerf.eval.poses import evaluate_poses  # noqa: E402
from mvgnerf.scenes.synthetic import SceneConfig, generate_scene  # noqa: E402
from mvgnerf.sfm import SfmConfig, run_sfm  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--presets", nargs="+", default=["object", "truck"])
    args = parser.parse_args()
    rows = []
    for preset in args.presets:
        with tempfile.TemporaryDirectory() as tmp:
            scene = generate_scene(SceneConfig(output=Path(tmp) / "scene", preset=preset))
            out = Path(tmp) / "sfm"
            run_sfm(SfmConfig(images=scene.images_dir, output=out, poses="estimate"))
            from mvgnerf.data.workspace import Workspace

            entry = Workspace(out).stage("sfm")
            views, _ = read_model(out / "sparse")
            reference, _ = read_model(scene.gt_dir / "sparse")
            ev = evaluate_poses(views, reference)
            t = entry["timings"]
            rows.append([
                preset, f"{ev['num_registered']}/{ev['num_reference']}", t["features"], t["matching"], t["mapping"],
                t["undistortion"], round(ev["rotation_error_deg"]["median"], 4), round(ev["rotation_error_deg"]["max"], 4),
                round(100 * ev["center_error"]["median"], 4), round(100 * ev["center_error"]["max"], 4),
            ])
    body = table(["scene", "registered", "features s", "matching s", "mapping s", "undistort s", "rot med deg",
                  "rot max deg", "centre med %", "centre max %"], rows)
    body += ("\n\n30 views at 320x240 per preset, `mvgnerf sfm --poses estimate` defaults, against the exact cameras "
             "after Umeyama Sim(3) alignment; centre errors in % of the camera-centre diameter. "
             "Targets: median rotation < 0.2 deg, median centre error < 0.5 %.")
    record("SfM on the synthetic scenes", body, id="sfm-synthetic")


if __name__ == "__main__":
    main()
