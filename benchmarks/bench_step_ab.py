"""Training-step throughput of the fast field, two code versions side by side in one run.

Each variant (``NAME=SRC``: a ``src/`` folder, e.g. of a ``git worktree`` of an older
commit) runs the same training steps in a fresh process with ``PYTHONPATH=SRC``, the
variants alternating round by round, so that a drift of the shared machine falls on
both; with ``--together`` the variants of a round run at once instead, one core each
(``--threads 1``), so that they share the machine's state at every moment. A step is what training does per batch, through the public API only (so older
code runs it too): ``render_rays`` with normals on 4,096 synthetic rays, a loss on
colour, depth and normals, backward, Adam, and an occupancy-grid update every 16 steps.
No workspace is needed: the rays look into the field's box from one side.

    python benchmarks/bench_step_ab.py --variants old=/tmp/old/src new=src --rounds 4
    python benchmarks/bench_step_ab.py --variants old=/tmp/old/src new=src --together --threads 1
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import record, table  # noqa: E402

_CHILD = """
import json, sys, time, torch
from mvgnerf.nerf.model import ModelConfig, RadianceModel
warmup, steps, threads = map(int, sys.argv[1:4])
torch.set_num_threads(threads)
torch.manual_seed(0)
m = RadianceModel(ModelConfig(field="fast", extent=(1.0, 0.8, 0.6)))
opt = torch.optim.Adam(m.parameters(), lr=1e-2)
g = torch.Generator().manual_seed(0)
R = 4096
target = torch.rand(R, 3, generator=g)

def step(i):
    o = torch.randn(R, 3, generator=g) * 0.2 + torch.tensor([0.0, 0.0, -3.0])
    d = torch.randn(R, 3, generator=g) * 0.25 + torch.tensor([0.0, 0.0, 1.0])
    out = m.render_rays(o, d / d[:, 2:3], train=True, generator=g, normals=True)
    loss = ((out["rgb"] - target).square().mean() + 0.01 * out["normal"].square().mean()
            + 0.01 * (out["depth"] - 3.0).abs().mean())
    opt.zero_grad()
    loss.backward()
    opt.step()
    if i % 16 == 0:
        m.occupancy.update(m.field.density, m.occupancy_threshold(), warmup=i < 64, generator=g)
    return int(out["num_samples"]), float(loss)

for i in range(warmup):  # the field and the grid take shape
    step(i)
t0, c0, n = time.perf_counter(), time.process_time(), 0
for i in range(steps):
    k, loss = step(warmup + i)
    n += k
wall, cpu = time.perf_counter() - t0, time.process_time() - c0
print(json.dumps({"samples_s": n / wall, "rays_s": steps * R / wall, "cpu_share": cpu / wall,
                  "samples_per_ray": n / steps / R, "loss": loss}))
"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--variants", nargs="+", required=True, metavar="NAME=SRC")
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--warmup", type=int, default=40)
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--together", action="store_true", help="run a round's variants at once (use --threads 1)")
    args = p.parse_args()
    variants = [(v.split("=", 1)[0], Path(v.split("=", 1)[1]).resolve()) for v in args.variants]
    runs: dict[str, list[dict]] = {name: [] for name, _ in variants}
    def start(src: Path) -> subprocess.Popen:
        return subprocess.Popen([sys.executable, "-c", _CHILD, str(args.warmup), str(args.steps), str(args.threads)],
                                env={**os.environ, "PYTHONPATH": str(src)}, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True)

    def finish(name: str, proc: subprocess.Popen, r: int) -> None:
        out, err = proc.communicate()
        if proc.returncode != 0:
            raise SystemExit(f"variant {name} failed:\n{err[-3000:]}")
        runs[name].append(json.loads(out.strip().splitlines()[-1]))
        print(f"round {r + 1} {name}: {runs[name][-1]}", flush=True)

    for r in range(args.rounds):
        if args.together:
            procs = [(name, start(src)) for name, src in variants]
            for name, proc in procs:
                finish(name, proc, r)
        else:
            for name, src in variants:
                finish(name, start(src), r)
    base = variants[0][0]
    rows = []
    for name, src in variants:
        s = [x["samples_s"] for x in runs[name]]
        ratios = [a["samples_s"] / b["samples_s"] for a, b in zip(runs[name], runs[base])]
        rows.append([name, *(round(x / 1e3) for x in s), round(statistics.median(s) / 1e3),
                     round(statistics.median(ratios), 3), f"{min(ratios):.3f}-{max(ratios):.3f}",
                     round(runs[name][0]["samples_per_ray"], 1), f"{runs[name][-1]['loss']:.6g}",
                     round(statistics.median(x["cpu_share"] for x in runs[name]), 2)])
    legend = "\n".join(f"- `{n}`: code in `{s}`" for n, s in variants)
    heads = ["variant", *(f"round {r + 1} (k samples/s)" for r in range(args.rounds)), "median (k samples/s)",
             f"median ratio to {base}", "ratio range", "samples/ray", "last loss", "CPU share"]
    body = (table(heads, rows) + f"\n\n{legend}\n\n{args.steps} training steps timed after {args.warmup}, "
            f"{args.threads} thread(s), 4,096 synthetic rays per step with normals, Adam and occupancy updates "
            "(the module doc of `benchmarks/bench_step_ab.py`); "
            + ("the variants of a round run at once, one process each" if args.together
               else "the variants alternate round by round, each run a fresh process") + ". Equal samples/ray and last loss mean the variants computed the same steps.")
    record("Training-step throughput, code versions side by side" + (", run at once" if args.together else ""), body,
           id="nerf-step-ab-together" if args.together else "nerf-step-ab")


if __name__ == "__main__":
    main()
