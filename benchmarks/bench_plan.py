"""Is the plan honest? Each stage's estimate against its actual time, on a first run
(an empty kernel cache: every kernel compiles) and on a warm one.

Cases (``--cases``), each the CLI as a user runs it, at its defaults:

* ``demo``: ``mvgnerf demo`` (``demo-quick``: ``mvgnerf demo --quick``);
* ``kermit``: ``mvgnerf run`` on the 11 kermit photos (estimated poses);
* ``dtu``: ``mvgnerf run`` on DTU scan 24's 49 photos with estimated poses (the images
  folder alone, so SfM estimates them).

``--cache cold`` points ``MVGNERF_CACHE`` at a new empty folder for each case; ``warm``
uses one shared folder, filled by a first untimed use if it is empty. The estimates and
actual seconds are read from the manifest (``stages.run`` / ``stages.compare``)::

    python benchmarks/bench_plan.py --cases demo kermit dtu --cache cold warm --record
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import record, table  # noqa: E402

MVGNERF = [sys.executable, "-m", "mvgnerf"]


def command(case: str, data: Path, out: Path) -> tuple[list, Path]:
    """The case's command and the workspace whose manifest holds the plan."""
    if case == "demo":
        return MVGNERF + ["demo", "-o", out], out / "scene"
    if case == "demo-quick":
        return MVGNERF + ["demo", "--quick", "-o", out], out / "scene"
    if case == "kermit":
        return MVGNERF + ["run", data / "kermit" / "images", "-o", out], out
    if case == "dtu":
        return MVGNERF + ["run", data / "dtu_scan24" / "image", "-o", out], out
    raise SystemExit(f"unknown case {case}")


def run_case(case: str, cache: Path, data: Path, scratch: Path) -> dict:
    out = scratch / case
    shutil.rmtree(out, ignore_errors=True)
    cmd, ws = command(case, data, out)
    log = scratch / f"{case}-{cache.name}.log"
    env = {**os.environ, "MVGNERF_CACHE": str(cache)}
    t = time.perf_counter()
    with open(log, "w") as f:
        done = subprocess.run([str(c) for c in cmd], stdout=f, stderr=subprocess.STDOUT, env=env)
    wall = time.perf_counter() - t
    if done.returncode:
        raise SystemExit(f"{case} failed ({done.returncode}); see {log}")
    stages = json.loads((ws / "manifest.json").read_text())["stages"]
    entry = stages.get("compare") or stages["run"]
    plan_lines = [line for line in log.read_text().splitlines() if "kernels ready" in line]
    return {"estimates": {e["stage"]: e["seconds"] for e in entry["estimates"]},
            "upfront": {e["stage"]: e["seconds"] for e in entry.get("estimates_upfront", entry["estimates"])},
            "actual": entry["stage_seconds"],
            "wall": wall, "kernels": plan_lines[0].strip() if plan_lines else ""}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cases", nargs="+", default=["demo", "kermit", "dtu"])
    p.add_argument("--cache", nargs="+", default=["cold", "warm"], choices=["cold", "warm"])
    p.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    p.add_argument("--scratch", type=Path, default=Path(tempfile.gettempdir()) / "mvgnerf-bench-plan")
    p.add_argument("--record", action="store_true")
    args = p.parse_args()
    args.scratch.mkdir(parents=True, exist_ok=True)
    results_path = args.scratch / "results.json"
    results = json.loads(results_path.read_text()) if results_path.is_file() else {}
    warm = args.scratch / "cache-warm"
    for mode in args.cache:
        for case in args.cases:
            key = f"{case}/{mode}"
            if key in results:
                continue
            if mode == "cold":
                cache = args.scratch / f"cache-cold-{case}"
                shutil.rmtree(cache, ignore_errors=True)
            else:
                cache = warm
                if not (warm / "ext").is_dir():  # fill it: the kernels of every stage, once
                    env = {**os.environ, "MVGNERF_CACHE": str(warm)}
                    subprocess.run([sys.executable, "-c", "from mvgnerf.plan import warm_kernels; warm_kernels()"],
                                   env=env, check=True)
            print(f"{key} ...", flush=True)
            results[key] = run_case(case, cache, args.data, args.scratch)
            results_path.write_text(json.dumps(results, indent=1))
    rows, ratios, first = [], [], []
    for key, r in results.items():
        for stage, seconds in r["actual"].items():
            est, up = r["estimates"].get(stage), r["upfront"].get(stage)
            ratio = None if not est else seconds / est
            if ratio is not None:
                ratios.append(ratio)
            if up:
                first.append(seconds / up)
            rows.append([key, stage, "-" if up is None else round(up), "-" if est is None else round(est),
                         round(seconds), "-" if not up else round(seconds / up, 2), "-" if ratio is None else round(ratio, 2)])
    body = table(["run / kernel cache", "stage", "planned (s)", "estimated before the stage (s)", "actual (s)",
                  "actual / planned", "actual / estimated"], rows)
    body += ("\n\nplanned: the plan printed after SfM (compare: before MVS); estimated before the stage: the same, "
             "but the renders' part measured again on the trained field once it exists (run: its render stage; "
             "compare: each NeRF row's renders and the +renders row).")
    if ratios:
        body += (f"\n\n{len(ratios)} estimated stages: actual / estimated from {min(ratios):.2f} to {max(ratios):.2f} "
                 f"(target 0.5 to 2), {sum(0.5 <= x <= 2 for x in ratios)} of {len(ratios)} within; actual / planned "
                 f"from {min(first):.2f} to {max(first):.2f}, {sum(0.5 <= x <= 2 for x in first)} of {len(first)} within.")
    body += "\n\nKernels (the plan's line): " + "; ".join(f"{k}: {r['kernels']}" for k, r in results.items())
    print(body)
    if args.record:
        record("The plan's estimates against the actual time of each stage, first and warm runs", body,
               id="plan-estimates")


if __name__ == "__main__":
    main()
