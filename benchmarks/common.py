"""Shared helpers of the benchmark scripts: machine description, tables, RESULTS.md.

``benchmarks/RESULTS.md`` is the current record: one section per benchmark, headed
``## <id>: <title>``, with the date, the machine and the exact command, so results can
be traced. :func:`record` prints a result and writes it under its id: a section with
that id is replaced in place, and the section it replaces is appended to the day's
history file ``benchmarks/log/<YYYY-MM-DD>-results-history.md`` (:data:`LOG_DIR`);
a new id is appended at the end. Either way the id's row of the index table at the
top of RESULTS.md gets the new date (a new id gets a row, with its title as "what").
Redirect both :data:`RESULTS` and :data:`LOG_DIR` to write elsewhere.
"""

from __future__ import annotations

import datetime as _dt
import os
import platform
import re
import shlex
import sys
import tempfile
import unicodedata
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "RESULTS.md"
LOG_DIR = RESULTS.parent / "log"
"""Where :func:`record` appends the sections it replaces, one file per UTC day."""

RESULTS_HEADER = """# Benchmark results

The project's current record: the latest result of each benchmark in `benchmarks/`, one section each, headed
`## <id>: <title>`, with the date, the machine and the command that reproduces it; written by
`benchmarks/common.py:record()`. Superseded results are in `benchmarks/log/`.

| id | what | date |
|---|---|---|
"""
HISTORY_HEADER = ("Append-only history of `benchmarks/RESULTS.md` up to {day}: superseded entries included, "
                  "newest last.\n")
_ID = re.compile(r"[a-z0-9]+(?:-[a-z0-9]+)*")


def machine() -> str:
    try:
        import torch

        torch_info = f"torch {torch.__version__}, {torch.get_num_threads()} threads"
    except ImportError:  # pragma: no cover
        torch_info = "no torch"
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (
        f"{platform.machine()} {platform.processor() or ''} {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, {torch_info}, load {load:.1f}"
    ).replace("  ", " ")


def training_throughput(run_dir: Path, from_step: int = 0) -> tuple[float | None, float | None]:
    """Mean rays/s and samples/s of a training run, per second of its clock, from its log:
    the mean logged batch times the steps between the first logged step at or after
    ``from_step`` and the last, over the time between them."""
    import json

    log = [json.loads(line) for line in (Path(run_dir) / "log.jsonl").read_text().splitlines()]
    steps = [e for e in log if "rays" in e and e["step"] >= from_step]
    if len(steps) < 2 or steps[-1]["time"] <= steps[0]["time"]:
        return None, None
    dt = steps[-1]["time"] - steps[0]["time"]
    n = steps[-1]["step"] - steps[0]["step"]
    per_step_rays = sum(e["rays"] for e in steps[1:]) / (len(steps) - 1)
    per_step_samples = sum(e["samples"] for e in steps[1:]) / (len(steps) - 1)
    return per_step_rays * n / dt, per_step_samples * n / dt


def table(header: list[str], rows: list[list]) -> str:
    def fmt(v) -> str:
        return f"{v:.4g}" if isinstance(v, float) else str(v)

    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines)


def slug(title: str) -> str:
    """The id :func:`record` derives from a title: lowercase ASCII letters and digits, every other run of
    characters one hyphen (``"NeRF time to quality"`` -> ``"nerf-time-to-quality"``)."""
    ascii_title = unicodedata.normalize("NFKD", title).encode("ascii", "ignore").decode()
    return re.sub(r"[^a-z0-9]+", "-", ascii_title.lower()).strip("-")


def _atomic_write(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, path.stat().st_mode & 0o777 if path.exists() else 0o644)
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def _update_index(head: str, id: str, title: str, date: str) -> str:
    """``head`` (RESULTS.md before its first section) with the id's index row dated ``date``, or a new row."""
    lines = re.findall(r"[^\n]*\n|[^\n]+\Z", head)
    for k, line in enumerate(lines):
        if line.startswith(f"| `{id}` |"):
            lines[k] = line.rstrip("\n").rstrip(" |").rsplit("|", 1)[0] + f"| {date} |\n"
            return "".join(lines)
    rows = [k for k, line in enumerate(lines) if line.startswith("|")]
    if not rows:
        return head
    lines.insert(rows[-1] + 1, f"| `{id}` | {title} | {date} |\n")
    return "".join(lines)


def record(title: str, body: str, id: str | None = None) -> None:
    """Print ``body`` and write it to RESULTS.md as the section ``## {id}: {title}``.

    ``id`` (default: :func:`slug` of ``title``) is the section's stable name, cited as
    ``benchmarks/RESULTS.md, `id```. A section with that id (from its heading to the next
    ``## `` heading or the end of the file) is replaced in place, and the replaced text is
    appended to ``LOG_DIR/<YYYY-MM-DD>-results-history.md`` (UTC; created with a header
    line if missing); a new id is appended at the end. The id's row of the index table
    is dated anew (or added). ``body`` must not hold ``## `` headings (``###`` is fine).
    RESULTS.md is written to a temporary file and renamed over, so it is never half written.
    """
    id = slug(title) if id is None else id
    if not _ID.fullmatch(id):
        raise ValueError(f"record: id {id!r} is not a lowercase slug (letters, digits, single hyphens)")
    command = "python " + " ".join(shlex.quote(a) for a in [os.path.relpath(sys.argv[0])] + sys.argv[1:])
    now = _dt.datetime.now(_dt.timezone.utc)
    date = now.strftime("%Y-%m-%d %H:%M UTC")
    body = body.strip("\n")
    section = f"## {id}: {title}\n\n- date: {date}\n- machine: {machine()}\n- command: `{command}`\n\n{body}\n"
    print("\n" + section)
    text = RESULTS.read_text() if RESULTS.exists() else RESULTS_HEADER
    lines = re.findall(r"[^\n]*\n|[^\n]+\Z", text)  # with their newlines; split on \n only
    heads = [k for k, line in enumerate(lines) if line.startswith("## ")]
    first = heads[0] if heads else len(lines)
    head = _update_index("".join(lines[:first]), id, title, date)
    start = next((k for k in heads if lines[k].startswith(f"## {id}:")), None)
    if start is None:
        sections = "".join(lines[first:]).rstrip("\n")
        new = head.rstrip("\n") + "\n\n" + (sections + "\n\n" if sections else "") + section
    else:
        end = next((k for k in heads if k > start), len(lines))
        old = "".join(lines[start:end]).strip("\n")
        LOG_DIR.mkdir(parents=True, exist_ok=True)
        log = LOG_DIR / f"{now:%Y-%m-%d}-results-history.md"
        if not log.exists():
            log.write_text(HISTORY_HEADER.format(day=f"{now:%Y-%m-%d}"))
        with open(log, "a") as f:
            f.write(f"\n{old}\n")
        rest = "".join(lines[end:])
        new = head + "".join(lines[first:start]) + section + ("\n" + rest if rest else "")
    _atomic_write(RESULTS, new)
