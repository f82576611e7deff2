"""Table 1 of the comparison as rows, Markdown and CSV, from the results dict.

``results["methods"]`` is a list of dicts, one per method, with the keys of
:data:`COLUMNS` (``None`` where a metric does not apply or is unavailable, e.g.
image metrics of the COLMAP + Poisson mesh, or LPIPS without its weights), and on
synthetic scenes ``per_class``: ``{class: {"precision", "recall", "num_mesh_samples",
"num_gt_points", ...}}`` (the second table, :func:`class_rows`, and the third,
:func:`error_share_rows`: where a mesh's errors are).
"""

from __future__ import annotations

import csv
import io

# key, header, format, better ("up", "down" or None)
COLUMNS: list[tuple[str, str, str, str | None]] = [
    ("psnr", "PSNR", ".2f", "up"),
    ("ssim", "SSIM", ".3f", "up"),
    ("lpips", "LPIPS", ".3f", "down"),
    ("chamfer", "CD", ".3e", "down"),
    ("fscore", "F-score", ".3f", "up"),
    ("depth_mae", "depth MAE", ".4f", "down"),
    ("normal_deg", "normal err (deg)", ".1f", "down"),
    ("train_seconds", "train s", ".0f", None),
    ("total_seconds", "total s", ".0f", None),
]


def _fmt(value, spec: str) -> str:
    if value is None:
        return "-"
    return format(value, spec)


def header() -> list[str]:
    return ["method"] + [h for _, h, _, _ in COLUMNS]


def rows(results: dict) -> list[list[str]]:
    """Formatted rows; the best value of each ranked column among the methods is
    marked with ``*`` (ties included)."""
    methods = results["methods"]
    best: dict[str, float] = {}
    for key, _, _, better in COLUMNS:
        vals = [m.get(key) for m in methods if m.get(key) is not None]
        if better and vals:
            best[key] = max(vals) if better == "up" else min(vals)
    out = []
    for m in methods:
        row = [m.get("label", m["name"])]
        for key, _, spec, _ in COLUMNS:
            text = _fmt(m.get(key), spec)
            if key in best and m.get(key) is not None and format(m[key], spec) == format(best[key], spec) and len(methods) > 1:
                text += "*"
            row.append(text)
        out.append(row)
    return out


# the per-class table's column order (eval.geometry.CLASS_TAGS, textured first)
CLASS_ORDER = ("textured", "textureless", "shiny", "thin", "ground")


def class_names(results: dict) -> list[str]:
    """Object classes scored in any method, in :data:`CLASS_ORDER` (others after)."""
    seen = {c for m in results["methods"] for c in (m.get("per_class") or {})}
    return [c for c in CLASS_ORDER if c in seen] + sorted(seen - set(CLASS_ORDER))


def class_header(results: dict) -> list[str]:
    return ["method"] + [f"{c} P / R" for c in class_names(results)]


def class_rows(results: dict) -> list[list[str]]:
    """Per method (those with per-class scores), precision / recall of each class at the
    F-score's tau; the best recall of each class is marked with ``*``."""
    names = class_names(results)
    methods = [m for m in results["methods"] if m.get("per_class")]
    best = {c: max((m["per_class"][c]["recall"] for m in methods if c in m["per_class"]), default=None) for c in names}
    out = []
    for m in methods:
        row = [m.get("label", m["name"])]
        for c in names:
            s = m["per_class"].get(c)
            if s is None:
                row.append("-")
                continue
            mark = "*" if len(methods) > 1 and format(s["recall"], ".3f") == format(best[c], ".3f") else ""
            row.append(f"{s['precision']:.3f} / {s['recall']:.3f}{mark}")
        out.append(row)
    return out


def error_share_header(results: dict) -> list[str]:
    return ["method"] + [f"{c} off / missed" for c in class_names(results)]


def error_share_rows(results: dict) -> list[list[str]]:
    """Per method, each class's share of the mesh's errors: of its samples farther than tau
    from the ground truth (off) and of the ground-truth points with no sample within tau
    (missed). A class with n mesh samples at precision P holds (1 - P) n off samples, so

        off_c = (1 - P_c) n_c / sum_k (1 - P_k) n_k,   missed_c = (1 - R_c) g_c / sum_k (1 - R_k) g_k

    (g: ground-truth points). Samples beyond the outlier cap of every ground-truth point
    belong to no class and are left out of the off shares. Methods whose per-class scores
    lack the counts are skipped."""
    names = class_names(results)
    out = []
    for m in results["methods"]:
        pc = m.get("per_class") or {}
        if not pc or any("num_mesh_samples" not in v or "num_gt_points" not in v for v in pc.values()):
            continue
        off = {c: (1 - v["precision"]) * v["num_mesh_samples"] for c, v in pc.items()}
        missed = {c: (1 - v["recall"]) * v["num_gt_points"] for c, v in pc.items()}
        t_off, t_missed = sum(off.values()), sum(missed.values())
        row = [m.get("label", m["name"])]
        for c in names:
            if c not in pc:
                row.append("-")
                continue
            share = [f"{x[c] / t:.2f}" if t > 0 else "-" for x, t in ((off, t_off), (missed, t_missed))]
            row.append(" / ".join(share))
        out.append(row)
    return out


def _markdown_table(head: list[str], body: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(r) + " |" for r in body]


def to_markdown(results: dict) -> str:
    lines = _markdown_table(header(), rows(results))
    if results.get("protocol"):
        lines += ["", results["protocol"], "CD: the paper's Chamfer distance, the sum of the two mean squared "
                  "nearest-neighbour distances (world units squared)."]
    if class_names(results):
        lines += ["", "By object class (the scene's tags): precision / recall at the F-score's tau; a mesh sample "
                  "belongs to the class of its nearest ground-truth point.", ""]
        lines += _markdown_table(class_header(results), class_rows(results))
        shares = error_share_rows(results)
        if shares:
            lines += ["", "Where the errors are: each class's share of the mesh samples off the ground truth "
                      "(beyond tau) and of the ground-truth points missed (none within tau).", ""]
            lines += _markdown_table(error_share_header(results), shares)
    return "\n".join(lines) + "\n"


def to_csv(results: dict) -> str:
    """Unformatted values (full precision), empty where a metric does not apply."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["method"] + [k for k, _, _, _ in COLUMNS])
    for m in results["methods"]:
        w.writerow([m["name"]] + ["" if m.get(k) is None else m[k] for k, _, _, _ in COLUMNS])
    return buf.getvalue()
