"""Speed of the synthetic scene generator (``mvgnerf scene``) per preset."""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import record, table  # noqa: E402

from mvgnerf.scenes.synthetic import SceneConfig, generate_scene  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--presets", nargs="+", default=["object", "truck"])
    parser.add_argument("--mesh", type=Path, default=None, help="also time rendering this mesh")
    parser.add_argument("--num-views", type=int, default=30)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    args = parser.parse_args()

    cases = [(p, None) for p in args.presets] + ([("mesh", args.mesh)] if args.mesh else [])
    rows = []
    for preset, mesh in cases:
        with tempfile.TemporaryDirectory() as tmp:
            cfg = SceneConfig(output=Path(tmp) / "ws", preset="object" if mesh else preset, mesh=mesh,
                              num_views=args.num_views, width=args.width, height=args.height)
            t0 = time.perf_counter()
            ws = generate_scene(cfg)
            total = time.perf_counter() - t0
            entry = ws.stage("scene")
            render = entry["timings"]["render"]
            rays = args.num_views * args.width * args.height * (cfg.supersample**2 + 1)
            rows.append([
                preset if not mesh else mesh.name, f"{args.width}x{args.height}", args.num_views,
                round(total, 2), round(render / args.num_views, 3), round(entry["timings"]["ground_truth"], 2),
                round(rays / render / 1e6, 2), entry["counts"]["gt_points"],
            ])
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    body = table(
        ["scene", "size", "views", "total s", "render s/view", "ground truth s", "primary Mrays/s", "GT points"], rows
    ) + f"\n\nPeak memory (max RSS): {peak:.0f} MiB. Primary rays count the supersampled colour rays plus the centre ray; shadow rays come on top."
    record("Synthetic scene generator", body, id="scene-generator")


if __name__ == "__main__":
    main()
