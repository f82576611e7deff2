"""Scale-out on this machine: MVS on 1 and 2 Ray workers, and 1- against 2-rank training.

1. ``mvgnerf mvs`` on the built-in object scene (``--views`` views at ``--width`` x
   ``--height``): the local executor (1 and 2 torch threads), then Ray clusters of 1
   and 2 CPUs (one task per image, 1 thread each). Reported: wall time, the speed-up of
   2 workers over 1, and the overhead per task of Ray against the local executor at the
   same thread count. The maps are checked bit-equal to the local executor's.
2. ``mvgnerf train`` (fast field, mvg-nerf) for ``--steps`` steps with 1 rank of 2
   threads and 2 ranks (torchrun, gloo) of 1 thread: rays/s and samples/s of the
   global batch.
3. The scaling model for 1,000 photos at 1600x1200 on K nodes, from the measured cost
   per pixel and the data each task moves.

    python benchmarks/bench_cluster.py
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import record, table  # noqa: E402


def mvs_runs(scene: Path, root: Path) -> tuple[list[list], dict]:
    import ray
    import torch

    from mvgnerf.data.arrays import read_array
    from mvgnerf.data.executor import ClusterOptions
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.mvs import MvsConfig, run_mvs

    os.environ.setdefault("RAY_worker_niceness", "0")
    runs, maps, info = [], {}, {}
    for name, threads, cpus in (("local", 1, None), ("local", 2, None), ("ray", 1, 1), ("ray", 1, 2)):
        dst = root / f"mvs-{name}-{threads}-{cpus}"
        shutil.rmtree(dst, ignore_errors=True)
        shutil.copytree(scene, dst, ignore=shutil.ignore_patterns("stereo"))
        if cpus is not None:
            ray.init(num_cpus=cpus, include_dashboard=False, log_to_driver=False)
        torch.set_num_threads(threads)
        t0 = time.perf_counter()
        run_mvs(MvsConfig(workspace=dst, cluster=ClusterOptions(executor=name)))
        wall = time.perf_counter() - t0
        if cpus is not None:
            ray.shutdown()
        entry = Workspace(dst).stage("mvs")
        tasks = sum(1 for v in entry["per_image"].values() for k in ("photometric", "geometric") if "seconds" in v.get(k, {}))
        task_s = sum(v[k]["seconds"] for v in entry["per_image"].values() for k in ("photometric", "geometric")
                     if "seconds" in v.get(k, {}))
        got = {p.name: read_array(p) for p in sorted((dst / "stereo" / "depth_maps").glob("*.bin"))}
        label = f"{name}, {threads} thread" + (f", {cpus} worker(s)" if cpus else "")
        same = "-" if not maps else all(np.array_equal(got[n], maps[n]) for n in maps)
        maps = maps or got
        runs.append([label, tasks, round(wall, 1), round(wall / tasks, 2), round(task_s / tasks, 2), same])
        info[(name, threads, cpus)] = {"wall": wall, "tasks": tasks, "task_s": task_s}
    return runs, info


def train_runs(ws: Path, steps: int) -> list[list]:
    from mvgnerf.nerf import TrainConfig, run_train

    rows = []
    for ranks, threads in ((1, 2), (2, 1)):
        name = f"bench-ranks-{ranks}"
        t0 = time.perf_counter()
        run_train(TrainConfig(workspace=ws, method="mvg-nerf", run_name=name, steps=steps, eval_every=0, eval_views=0,
                              checkpoint_every=0, log_every=10, progress=False, overwrite=True, threads=threads,
                              nproc=ranks))
        wall = time.perf_counter() - t0
        log = [json.loads(line) for line in (ws / "nerf" / name / "log.jsonl").read_text().splitlines()]
        steps_log = [e for e in log if "rays" in e and e["step"] >= steps // 3]
        dt = steps_log[-1]["time"] - steps_log[0]["time"]
        n = steps_log[-1]["step"] - steps_log[0]["step"]
        rays = np.mean([e["rays"] for e in steps_log[1:]]) * n / dt
        samples = np.mean([e["samples"] for e in steps_log[1:]]) * n / dt
        rows.append([ranks, threads, steps, round(wall, 1), round(rays), round(samples),
                     round(steps_log[-1]["total"], 4)])
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", type=Path, default=Path("/tmp/mvgnerf-bench-cluster"))
    p.add_argument("--views", type=int, default=12)
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--steps", type=int, default=300)
    args = p.parse_args()
    from mvgnerf.confidence import ConfidenceConfig, run_confidence
    from mvgnerf.scenes.synthetic import SceneConfig, generate_scene

    args.root.mkdir(parents=True, exist_ok=True)
    scene = generate_scene(SceneConfig(output=args.root / "scene", num_views=args.views, width=args.width,
                                       height=args.height, overwrite=True)).root
    rows, info = mvs_runs(scene, args.root)
    local1, ray1, ray2 = info[("local", 1, None)], info[("ray", 1, 1)], info[("ray", 1, 2)]
    overhead = (ray1["wall"] - ray1["task_s"]) / ray1["tasks"]  # outside the tasks: scheduling, shipping, writing
    local_overhead = (local1["wall"] - local1["task_s"]) / local1["tasks"]
    px = args.width * args.height
    per_px = local1["wall"] / local1["tasks"] / px  # s per pixel per pass, 1 thread, 6 sources
    body = (table(["executor", "tasks", "wall s", "wall s/task", "s/task (in task)", "maps equal local"], rows)
            + f"\n\nBuilt-in object scene, {args.views} views at {args.width}x{args.height}, default MVS settings "
            f"(at most 6 sources, photometric + geometric pass). Speed-up of 2 Ray workers over 1: "
            f"**{ray1['wall'] / ray2['wall']:.2f}x**. Time outside the tasks per task (scheduling, worker start-up, "
            f"the driver reading, shipping and writing): **{overhead:.2f} s** with Ray on one worker, "
            f"{local_overhead:.2f} s with the local executor. 's/task (in task)' is the PatchMatch itself, timed in "
            "the task; a Ray worker runs it with OMP_NUM_THREADS=1 from its start, the local executor with "
            "torch.set_num_threads in a process that started with two.")
    record("Cluster: MVS on Ray workers", body, id="cluster-mvs-ray")

    run_confidence(ConfidenceConfig(workspace=args.root / "mvs-local-2-None"))
    trows = train_runs(args.root / "mvs-local-2-None", args.steps)
    tbody = (table(["ranks", "threads/rank", "steps", "wall s", "rays/s", "samples/s", "final loss"], trows)
             + f"\n\nmvg-nerf, fast field, on the same workspace; rays/s and samples/s of the global batch from the "
             f"training log after step {args.steps // 3} (wall time of the training steps, the slowest rank's; 'wall s' "
             "also holds the start-up: torchrun, each rank's imports and ray bank). 2 ranks of 1 thread against 1 "
             "rank of 2 threads on the same cores: the all-reduce of every gradient per step is the difference; the "
             "gain comes where each rank has its own cores or GPU.")
    record("Cluster: data-parallel training, 1 and 2 ranks", tbody, id="cluster-data-parallel")

    # the scaling model: 1,000 photos at 1600x1200
    n, big = 1000, 1600 * 1200
    task_s = per_px * big  # one pass, one core
    inputs = 7 * big * 4 + 6 * big * 4  # grey ref + 6 sources, + the sources' depth (geometric pass), float32
    outputs = big * 4 * 4  # depth + normal
    lines = [
        f"- Measured here: {per_px * 1e6:.1f} µs per pixel per pass on one core with 6 sources, so one 1600x1200 "
        f"image takes about {task_s / 60:.1f} core-minutes per pass, {2 * task_s / 60:.1f} for both passes.",
        f"- 1,000 photos: {2 * n * task_s / 3600:.0f} core-hours. On K nodes of C cores, one task per core: "
        f"about {2 * n * task_s / 3600:.0f} / (K C) hours, e.g. {2 * n * task_s / 3600 / (8 * 16):.1f} h on 8 nodes "
        "of 16 cores, plus Ray's overhead per task (above), which is small against minutes of work.",
        f"- Data per task without a shared file system: inputs up to {inputs / 1e6:.0f} MB (reference and 6 source "
        f"images as float32 grey, the sources' depth maps in the geometric pass), outputs {outputs / 1e6:.0f} MB "
        "(depth and normal maps).",
        f"- Where the driver becomes the bottleneck: it reads, ships and writes about {(inputs + outputs) / 1e6:.0f} MB "
        f"per task; at 1 GB/s that is {(inputs + outputs) / 1e9:.2f} s, against {task_s:.0f} s of work per task per "
        f"core, so one driver keeps up with about {task_s / ((inputs + outputs) / 1e9):.0f} busy cores. Beyond that, "
        "`--shared-workspace` lets the workers read and write the workspace themselves and the driver only "
        "schedules; the confidence stage ships depth maps only (smaller), and ē is one sum on the driver.",
    ]
    record("Cluster: scaling model for 1,000 photos at 1600x1200", "\n".join(lines), id="cluster-scaling-model")


if __name__ == "__main__":
    main()
