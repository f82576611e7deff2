"""Table 1: best-value marks, missing values and CSV round trip."""

import csv
import io

from mvgnerf.report import tables


def _results():
    return {"methods": [
        {"name": "nerf", "label": "NeRF", "psnr": 25.0, "ssim": 0.8, "lpips": None, "chamfer": 2e-3, "fscore": 0.5},
        {"name": "mvg-nerf", "label": "MVG-NeRF", "psnr": 24.9, "ssim": 0.81, "lpips": None, "chamfer": 1e-3, "fscore": 0.7},
        {"name": "colmap-poisson", "label": "COLMAP", "chamfer": 3e-3, "fscore": 0.6},
    ]}


def test_best_of_each_column_is_marked_and_missing_is_a_dash():
    rows = {r[0]: r for r in tables.rows(_results())}
    head = tables.header()
    col = {h: i for i, h in enumerate(head)}
    assert rows["NeRF"][col["PSNR"]] == "25.00*"
    assert rows["MVG-NeRF"][col["PSNR"]] == "24.90"
    assert rows["MVG-NeRF"][col["CD"]].endswith("*")  # lower is better
    assert not rows["COLMAP"][col["CD"]].endswith("*")
    assert rows["MVG-NeRF"][col["F-score"]] == "0.700*"
    assert rows["COLMAP"][col["PSNR"]] == "-" and rows["NeRF"][col["LPIPS"]] == "-"


def test_markdown_has_one_line_per_method_and_csv_keeps_full_precision():
    md = tables.to_markdown(_results()).strip().splitlines()
    assert len(md) == 2 + 3 and md[0].startswith("| method |")
    rows = list(csv.DictReader(io.StringIO(tables.to_csv(_results()))))
    assert [r["method"] for r in rows] == ["nerf", "mvg-nerf", "colmap-poisson"]
    assert float(rows[1]["chamfer"]) == 1e-3 and rows[2]["psnr"] == ""


def test_class_table_marks_the_best_recall_per_class_and_skips_methods_without_classes():
    results = _results()
    results["methods"][1]["per_class"] = {"shiny": {"precision": 0.9, "recall": 0.4}, "textured": {"precision": 0.95, "recall": 0.9}}
    results["methods"][2]["per_class"] = {"shiny": {"precision": 0.8, "recall": 0.6}, "thin": {"precision": 0.5, "recall": 0.1}}
    assert tables.class_names(results) == ["textured", "shiny", "thin"]
    assert tables.class_header(results) == ["method", "textured P / R", "shiny P / R", "thin P / R"]
    rows = {r[0]: r for r in tables.class_rows(results)}
    assert set(rows) == {"MVG-NeRF", "COLMAP"}  # NeRF has no per-class scores
    assert rows["MVG-NeRF"] == ["MVG-NeRF", "0.950 / 0.900*", "0.900 / 0.400", "-"]
    assert rows["COLMAP"] == ["COLMAP", "-", "0.800 / 0.600*", "0.500 / 0.100*"]
    md = tables.to_markdown(results)
    assert "| method | textured P / R | shiny P / R | thin P / R |" in md and md.count("| COLMAP |") == 2
    assert "By object class" not in tables.to_markdown(_results())


def test_error_shares_count_off_samples_and_missed_points_per_class():
    results = _results()
    # 1000 samples at P 0.9 hold 100 off, 500 at P 0.6 hold 200: shares 1/3 and 2/3; recall likewise
    results["methods"][1]["per_class"] = {
        "textured": {"precision": 0.9, "recall": 0.95, "num_mesh_samples": 1000, "num_gt_points": 2000},
        "shiny": {"precision": 0.6, "recall": 0.7, "num_mesh_samples": 500, "num_gt_points": 1000},
    }
    results["methods"][2]["per_class"] = {"shiny": {"precision": 0.8, "recall": 0.6}}  # no counts: skipped
    assert tables.error_share_header(results) == ["method", "textured off / missed", "shiny off / missed"]
    rows = tables.error_share_rows(results)
    assert rows == [["MVG-NeRF", "0.33 / 0.25", "0.67 / 0.75"]]  # missed: 100 and 300 of 400
    md = tables.to_markdown(results)
    assert "Where the errors are" in md and "| MVG-NeRF | 0.33 / 0.25 | 0.67 / 0.75 |" in md
    # a perfect mesh has no errors to share
    results["methods"][1]["per_class"]["textured"].update(precision=1.0, recall=1.0)
    results["methods"][1]["per_class"]["shiny"].update(precision=1.0, recall=1.0)
    assert tables.error_share_rows(results) == [["MVG-NeRF", "- / -", "- / -"]]
