"""instant-ngp / nerfstudio ``transforms.json`` (the "NeRF" format).

Conventions of the format, and what this reader does with them:

* ``transform_matrix`` is a ``[4, 4]`` camera-to-world matrix in **OpenGL** camera
  axes (x right, y up, z backwards). This module is the only place where it becomes
  mvgnerf's OpenCV convention: ``c2w_cv = c2w_gl @ diag(1, -1, -1, 1)`` (flip the
  camera's y and z axes) and ``cam_from_world = inverse(c2w_cv)``, the exact matrix
  inverse: exported rotations are orthonormal only to rounding (1e-6 for the fox),
  and the imported camera must project exactly like the file's matrix.
* Intrinsics are global (top level) or per frame (a frame's keys override the top
  level): ``fl_x, fl_y, cx, cy, w, h``; ``fl_x`` may instead come from
  ``camera_angle_x`` (``fl_x = w / 2 / tan(camera_angle_x / 2)``), ``fl_y`` from
  ``camera_angle_y`` or else equals ``fl_x``; ``cx, cy`` default to the image centre
  and ``w, h`` to the image file's size (nerf-synthetic stores only
  ``camera_angle_x``).
* ``cx, cy`` are COLMAP's: instant-ngp's ``scripts/colmap2nerf.py`` copies them from
  COLMAP's ``cameras.txt`` unchanged (``cx = float(els[6])`` for PINHOLE/OPENCV) and
  defaults them to ``w / 2``, which is the image centre only in COLMAP's convention
  (pixel centres at ``j + 0.5``); nerfstudio's COLMAP export
  (``process_data/colmap_utils.py: parse_colmap_camera_params``) copies them too.
  So no half-pixel shift is applied.
* Distortion is OpenCV's ``k1 k2 p1 p2 (k3)``. Fisheye models
  (``camera_model: OPENCV_FISHEYE``, ``is_fisheye``) and ``k4`` are not supported.
* ``file_path`` is relative to the json's folder and may omit the extension (the
  nerf-synthetic data sets write ``./train/r_0``); the first existing file among the
  usual image extensions is taken. A frame's ``mask_path`` (nerfstudio) becomes a mask.

* nerf-synthetic (Blender) captures come as ``transforms_train.json``,
  ``transforms_test.json`` and ``transforms_val.json`` instead of one ``transforms.json``:
  a folder without ``transforms.json`` but with ``transforms_train.json`` is read as
  the train and test views of the capture's own split (:attr:`PosedImages.split`);
  the val views are left out, as NeRF's benchmark trains on train and scores on test.

View names are the image paths relative to the deepest folder holding all images, with
``/`` made ``_`` so that the workspace's ``images/`` stays flat and names stay unique
(``images/0001.jpg`` -> ``0001.jpg``; nerf-synthetic's ``train/r_0.png`` and
``test/r_0.png`` -> ``train_r_0.png`` and ``test_r_0.png``).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from mvgnerf.data.camera import Camera, View
from mvgnerf.data.images import IMAGE_EXTENSIONS
from mvgnerf.data.readers.base import GivenSplit, PosedImages, as_path, checked_pose, image_size
from mvgnerf.errors import MvgnerfError

FORMAT = "transforms.json"
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])  # flips camera y and z: OpenGL <-> OpenCV axes
_SUPPORTED_MODELS = ("OPENCV", "PINHOLE", "SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL")
_FIX = "see https://docs.nerf.studio/quickstart/data_conventions.html for the format"
SPLIT_FILES = {"train": "transforms_train.json", "test": "transforms_test.json"}  # nerf-synthetic
LEFT_OUT_FILE = "transforms_val.json"  # not imported (module doc)


def cam_from_world_from_gl(c2w_gl: np.ndarray, what: str) -> np.ndarray:
    """OpenGL camera-to-world ``[4, 4]`` -> OpenCV ``cam_from_world`` ``[3, 4]``."""
    c2w_cv = np.asarray(c2w_gl, dtype=np.float64) @ GL_TO_CV  # [4, 4]
    checked_pose(c2w_cv[:3, :3], c2w_cv[:3, 3], what)  # checks only
    if np.abs(c2w_cv[3] - [0.0, 0.0, 0.0, 1.0]).max() > 1e-9:
        raise MvgnerfError(f"{what}: the last row must be (0, 0, 0, 1)")
    # the exact inverse, not R^T: the stored rotations are orthonormal only to
    # rounding (~1e-6 for instant-ngp's fox), and R^T would move pixels by ~1e-5
    return np.linalg.inv(c2w_cv)[:3]  # [3, 4]


def _load_json(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise MvgnerfError(
            f"{path} is not valid JSON: {exc.msg} at line {exc.lineno}, column {exc.colno}",
            hint="fix the file (a trailing comma or a truncated write is the usual cause)",
        ) from exc
    except (OSError, UnicodeDecodeError) as exc:
        raise MvgnerfError(f"cannot read {path}: {exc}") from exc
    if not isinstance(data, dict):
        raise MvgnerfError(f"{path} must hold a JSON object with a 'frames' list", hint=_FIX)
    frames = data.get("frames")
    if not isinstance(frames, list) or not frames:
        raise MvgnerfError(
            f"{path} has no 'frames' list (or it is empty)",
            hint="add a 'frames' list with one {'file_path', 'transform_matrix'} entry per image; " + _FIX,
        )
    return data


def _number(d: dict, key: str, path: Path, where: str) -> float | None:
    if key not in d or d[key] is None:
        return None
    try:
        value = float(d[key])
    except (TypeError, ValueError):
        raise MvgnerfError(f"{path}: '{key}' of {where} is not a number: {d[key]!r}") from None
    if not math.isfinite(value):
        raise MvgnerfError(f"{path}: '{key}' of {where} is not finite: {d[key]!r}")
    return value


def _resolve_image(root: Path, file_path: Any, path: Path, where: str) -> Path:
    """The image file of a frame; tries the usual extensions when it has none."""
    if not isinstance(file_path, str) or not file_path:
        raise MvgnerfError(f"{path}: {where} has no 'file_path' string", hint=_FIX)
    p = Path(file_path)
    p = p if p.is_absolute() else root / p
    # absolute but not resolved: symlinked images keep their own names
    for q in [p] + [p.with_name(p.name + e) for e in IMAGE_EXTENSIONS + tuple(e.upper() for e in IMAGE_EXTENSIONS)]:
        if q.is_file():
            return Path(os.path.abspath(q))
    raise MvgnerfError(
        f"{path}: image '{file_path}' of {where} does not exist (looked for {p})",
        hint="image paths are relative to the folder of the json file; restore the image or remove the frame",
    )


def _camera(params: dict, image: Path, path: Path, where: str) -> Camera:
    """The intrinsics of a frame: its own keys over the top-level ones."""
    num = lambda key: _number(params, key, path, where)  # noqa: E731
    model = params.get("camera_model", "OPENCV")
    if model not in _SUPPORTED_MODELS or params.get("is_fisheye"):
        raise MvgnerfError(
            f"{path}: camera model {model!r}{' (fisheye)' if params.get('is_fisheye') else ''} "
            f"of {where} is not supported",
            hint=f"use one of {', '.join(_SUPPORTED_MODELS)}",
        )
    if num("k4"):
        raise MvgnerfError(
            f"{path}: distortion coefficient k4 of {where} is not supported (OpenCV k1 k2 p1 p2 k3 only)"
        )
    w, h = num("w"), num("h")
    if w is None or h is None:
        w, h = image_size(image)
    fx, fy = num("fl_x"), num("fl_y")
    if fx is None:
        angle_x = num("camera_angle_x")
        if angle_x is None:
            raise MvgnerfError(
                f"{path}: {where} has no focal length ('fl_x' or 'camera_angle_x')",
                hint="add 'fl_x' (pixels) or 'camera_angle_x' (radians) at the top level or per frame",
            )
        fx = 0.5 * w / math.tan(0.5 * angle_x)
    if fy is None:
        angle_y = num("camera_angle_y")
        fy = fx if angle_y is None else 0.5 * h / math.tan(0.5 * angle_y)
    cx = num("cx")
    cy = num("cy")
    cx = 0.5 * w if cx is None else cx
    cy = 0.5 * h if cy is None else cy
    dist = [num(k) or 0.0 for k in ("k1", "k2", "p1", "p2", "k3")]
    if not (fx > 0 and fy > 0):
        raise MvgnerfError(f"{path}: focal lengths of {where} must be positive, got {fx}, {fy}")
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return Camera(int(round(w)), int(round(h)), K, np.array(dist))


def _pose(frame: dict, path: Path, where: str) -> np.ndarray:
    try:
        m = np.array(frame["transform_matrix"], dtype=np.float64)  # [4, 4] (or [3, 4])
    except KeyError:
        raise MvgnerfError(f"{path}: {where} has no 'transform_matrix'", hint=_FIX) from None
    except (TypeError, ValueError):
        raise MvgnerfError(f"{path}: 'transform_matrix' of {where} is not a 4x4 matrix of numbers") from None
    if m.shape == (3, 4):
        m = np.vstack([m, [0.0, 0.0, 0.0, 1.0]])
    if m.shape != (4, 4):
        raise MvgnerfError(f"{path}: 'transform_matrix' of {where} has shape {m.shape}, expected 4x4")
    return cam_from_world_from_gl(m, f"{path}: 'transform_matrix' of {where}")


def _names(paths: list[Path]) -> list[str]:
    """Paths relative to the deepest folder that holds all of them, ``/`` as ``_``."""
    common = Path(os.path.commonpath([str(p.parent) for p in paths]))
    names = [p.relative_to(common).as_posix().replace("/", "_") for p in paths]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise MvgnerfError(f"image names {', '.join(dup[:3])} would not be unique in the workspace's flat images/",
                           hint="rename the images so that their paths differ in more than a '/' or '_'")
    return names


def _read_frames(path: Path) -> tuple[list[Path], list[Camera], list[np.ndarray], list[Path | None]]:
    """The image, camera, ``cam_from_world`` and mask (or ``None``) of every frame of one json file."""
    data = _load_json(path)
    root = path.parent
    top = {k: v for k, v in data.items() if k != "frames"}
    images, cameras, poses, masks = [], [], [], []
    for i, frame in enumerate(data["frames"]):
        if not isinstance(frame, dict):
            raise MvgnerfError(f"{path}: frame {i} is not a JSON object", hint=_FIX)
        where = f"frame {i} ({frame.get('file_path', '?')})"
        image = _resolve_image(root, frame.get("file_path"), path, where)
        images.append(image)
        cameras.append(_camera({**top, **frame}, image, path, where))
        poses.append(_pose(frame, path, where))
        masks.append(_resolve_image(root, frame["mask_path"], path, where + " mask") if "mask_path" in frame else None)
    return images, cameras, poses, masks


def _posed(images, cameras, poses, masks, what: Path | str, subsets: list[str] | None = None,
           source: str = "") -> PosedImages:
    if len(set(images)) != len(images):
        raise MvgnerfError(f"{what}: several frames name the same image", hint="remove the duplicate frames")
    names = _names(images)
    split = None
    if subsets is not None:
        split = GivenSplit(tuple(n for n, s in zip(names, subsets) if s == "train"),
                           tuple(n for n, s in zip(names, subsets) if s == "test"), source)
    return PosedImages(
        views=[View(n, c, p) for n, c, p in zip(names, cameras, poses)],
        image_paths=dict(zip(names, images)),
        format=FORMAT,
        masks={n: m for n, m in zip(names, masks) if m is not None},
        split=split,
    )


def has_split_files(folder: Path) -> bool:
    """A nerf-synthetic style folder: ``transforms_train.json`` and no ``transforms.json``."""
    return (folder / SPLIT_FILES["train"]).is_file() and not (folder / "transforms.json").is_file()


def read_split_transforms(folder: str | os.PathLike) -> PosedImages:
    """The train and test views of ``transforms_train.json`` + ``transforms_test.json``
    with their split (only train when there is no test file; the val file is left out)."""
    folder = as_path(folder)
    files = {s: folder / f for s, f in SPLIT_FILES.items() if (folder / f).is_file()}
    if "train" not in files:
        raise MvgnerfError(f"{folder} has no {SPLIT_FILES['train']}", hint="pass a folder with the split files")
    images, cameras, poses, masks, subsets = [], [], [], [], []
    for subset, path in files.items():
        frames = _read_frames(path)
        for acc, part in zip((images, cameras, poses, masks), frames):
            acc.extend(part)
        subsets += [subset] * len(frames[0])
    source = " + ".join(p.name for p in files.values())
    if (folder / LEFT_OUT_FILE).is_file():
        source += f" ({LEFT_OUT_FILE} left out)"
    return _posed(images, cameras, poses, masks, folder, subsets if "test" in files else None, source)


def read_transforms_json(path: str | os.PathLike) -> PosedImages:
    """Read a ``transforms.json`` (a file, or a folder holding ``transforms.json``, or a
    nerf-synthetic folder of ``transforms_{train,test}.json``: :func:`read_split_transforms`)."""
    path = as_path(path)
    if path.is_dir():
        if has_split_files(path):
            return read_split_transforms(path)
        path = path / "transforms.json"
    if not path.is_file():
        raise MvgnerfError(f"{path} does not exist", hint="pass a transforms.json or the folder that holds it")
    return _posed(*_read_frames(path), path)
