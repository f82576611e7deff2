"""Inference rendering: seconds per view (rgb + depth + normal) of a trained run, code
versions side by side.

Each ``--variants NAME=SRC`` (a ``src/`` folder) renders every test view of each
workspace's run in its own process (``mvgnerf render``'s ``render_view``, with normals,
after the allocator setting ``mvgnerf render`` makes), one view once to warm up, then
each view ``--passes`` times. The variants take turns, ``--repeats`` rounds, so a drift
of the shared machine falls on all of them; the table gives the median over every
timed view, and its fastest round's median. The outputs of every variant are compared
with the first's (rgb, depth, normal, opacity: the largest difference)::

    git worktree add /tmp/old COMMIT
    python benchmarks/bench_render.py --workspaces WS_OBJECT WS_TRUCK --run mvg \\
        --variants old=/tmp/old/src new=src
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

SRC = Path(__file__).resolve().parents[1] / "src"


def child(args: argparse.Namespace) -> None:
    sys.path.insert(0, str(args.src))
    import numpy as np
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    from mvgnerf.data.normalization import Normalization
    from mvgnerf.data.workspace import Workspace
    from mvgnerf.nerf.checkpoint import load_model, resolve_run_dir
    from mvgnerf.nerf.data import view_rays
    from mvgnerf.nerf.render import render_view
    from mvgnerf.nerf.train import keep_freed_memory

    keep_freed_memory()
    ws = Workspace(args.ws)
    ws.read_manifest()
    model, state = load_model(resolve_run_dir(ws.root, args.run or None), "cpu")
    norm = Normalization.from_dict(state["normalization"])
    views = {v.name: v for v in ws.views()}
    vrs = [view_rays(views[n], norm, True, ws) for n in ws.split().test]
    first = render_view(model, vrs[0], "cpu")  # warm-up (and the outputs compared)
    np.savez(args.out.with_suffix(".npz"), **first)
    wall, cpu = [], []
    for _ in range(args.passes):
        for vr in vrs:
            t0, c0 = time.perf_counter(), time.process_time()
            render_view(model, vr, "cpu")
            wall.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    o, d = vrs[0].rays("cpu")
    with torch.no_grad():
        num = sum(int(model.render_rays(o[s : s + 8192], d[s : s + 8192])["num_samples"])
                  for s in range(0, o.shape[0], 8192))
    args.out.write_text(json.dumps({"wall": wall, "cpu": cpu, "size": [vrs[0].width, vrs[0].height],
                                    "samples_per_ray": num / o.shape[0],
                                    "threads": torch.get_num_threads()}))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workspaces", type=Path, nargs="+", help="workspaces with a trained fast-field run")
    p.add_argument("--run", default="", help="run name under WS/nerf/ (default: the latest)")
    p.add_argument("--variants", nargs="+", default=[f"new={SRC}"], help="NAME=SRC: a src/ folder per code version")
    p.add_argument("--repeats", type=int, default=3, help="rounds of the variants taking turns")
    p.add_argument("--passes", type=int, default=2, help="times each test view is rendered per round")
    p.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    p.add_argument("--note", default="", help="a line added to the recorded result")
    p.add_argument("--record-id", default="render-speed")
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--src", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--ws", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        return child(args)
    import numpy as np

    from common import machine, record, table

    variants = [v.split("=", 1) for v in args.variants]
    # a label per workspace: its folder's name, with its parent's where two share it (WS/scene)
    names = [ws.name for ws in args.workspaces]
    labels = {ws: (ws.name if names.count(ws.name) == 1 else f"{ws.parent.name}/{ws.name}") for ws in args.workspaces}
    tmp = Path(tempfile.mkdtemp(prefix="bench_render_"))
    results: dict[tuple[str, str], list[dict]] = {}
    for rep in range(args.repeats):
        for ws in args.workspaces:
            for name, src in variants:
                out = tmp / f"{labels[ws].replace('/', '_')}-{name}-{rep}.json"
                cmd = [sys.executable, __file__, "--child", "--src", src, "--ws", str(ws), "--run", args.run,
                       "--out", str(out), "--passes", str(args.passes), "--threads", str(args.threads)]
                subprocess.run(cmd, check=True)
                res = json.loads(out.read_text())
                results.setdefault((labels[ws], name), []).append(res)
                print(f"round {rep + 1} {labels[ws]} {name}: median {statistics.median(res['wall']):.3f} s/view",
                      flush=True)
    rows = []
    for ws in args.workspaces:
        stem = labels[ws].replace("/", "_")
        ref = np.load(tmp / f"{stem}-{variants[0][0]}-0.npz")
        for name, _ in variants:
            runs = results[(labels[ws], name)]
            wall = [t for r in runs for t in r["wall"]]
            cpu = [t for r in runs for t in r["cpu"]]
            got = np.load(tmp / f"{stem}-{name}-0.npz")
            diff = max(float(np.abs(got[k] - ref[k]).max()) for k in ref.files)
            w, h = runs[0]["size"]
            rows.append([labels[ws], name, f"{w}x{h}", round(statistics.median(wall), 3),
                         round(min(statistics.median(r["wall"]) for r in runs), 3), round(statistics.median(cpu), 3),
                         round(runs[0]["samples_per_ray"], 1), diff])
    header = ["workspace", "variant", "size", "s / view (median)", "fastest round's median", "CPU s / view",
              "samples / ray", "largest output difference to the first variant"]
    body = [table(header, rows), ""]
    body += [f"- `{name}`: code in `{src}`" for name, src in variants]
    body += ["", f"Every test view of each workspace's run, rgb + depth (expected) + normal maps (`render_view`, as "
             f"`mvgnerf render` calls it), {args.passes} passes per round, {args.repeats} rounds with the variants "
             f"taking turns, each in its own process; {runs[0]['threads']} torch threads. Machine: {machine()}."]
    if args.note:
        body += ["", args.note]
    record("Inference rendering: seconds per view, code versions side by side", "\n".join(body), id=args.record_id)


if __name__ == "__main__":
    main()
