"""Finding the confidence stage's inputs in a workspace: MVS depth maps and source views.

Depth maps are the workspace's (:meth:`Workspace.depth_map_path`), ``KIND`` ``geometric``
or ``photometric``. Source views come from ``stereo/patch-match.cfg``
(:func:`mvgnerf.data.stereo.read_patch_match_cfg`); ``__auto__, N`` and ``__all__``
(COLMAP's automatic choices) and references the file does not list fall back to every
other training view with a depth map.
"""

from __future__ import annotations

from mvgnerf.data.workspace import Workspace
from mvgnerf.errors import MvgnerfError

DEPTH_KINDS = ("geometric", "photometric")  # the preferred first


def resolve_depth_kind(ws: Workspace, names: list[str], kind: str) -> str:
    """``geometric`` or ``photometric``; ``auto`` picks geometric when any of ``names`` has one.

    Raises :class:`MvgnerfError` when none of ``names`` has a depth map of that kind.
    """
    have = {k: [n for n in names if ws.depth_map_path(n, k).exists()] for k in DEPTH_KINDS}
    hint = "run `mvgnerf mvs WS` first: it writes stereo/depth_maps/NAME.geometric.bin for the training images"
    if not any(have.values()):
        where = ws.depth_maps_dir
        found = sorted(p.name for p in where.glob("*.bin"))[:3] if where.is_dir() else []
        detail = f" (found {', '.join(found)}, none for a training image)" if found else ""
        raise MvgnerfError(f"no MVS depth maps for the training images in {where}{detail}", hint=hint)
    if kind == "auto":
        return "geometric" if have["geometric"] else "photometric"
    if kind not in DEPTH_KINDS:
        raise MvgnerfError(f"depth kind must be auto, geometric or photometric, got {kind!r}")
    if not have[kind]:
        other = [k for k in DEPTH_KINDS if k != kind][0]
        raise MvgnerfError(
            f"no {kind} depth maps in {ws.depth_maps_dir} (there are {other} ones)",
            hint=f"pass --depth-kind {other} or --depth-kind auto",
        )
    return kind


def source_views(
    refs: list[str], available: set[str], patch_match: dict[str, list[str] | None] | None
) -> dict[str, list[str]]:
    """Source views per reference: those listed in ``patch_match`` that have a depth map.

    Falls back to every other image in ``available`` (sorted) when there is no config,
    it does not list the reference, lists it as ``__auto__``/``__all__``, or none of
    its listed sources has a depth map.
    """
    out = {}
    for ref in refs:
        listed = (patch_match or {}).get(ref)
        chosen = [s for s in (listed or []) if s in available and s != ref]
        chosen = list(dict.fromkeys(chosen))  # unique, in the listed order
        out[ref] = chosen or sorted(s for s in available if s != ref)
    return out
