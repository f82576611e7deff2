"""The MVG-NeRF loss, term by term, and the training methods that choose its terms.

``L = L_rgb + λ_geom (L_depth + L_norm)`` (Orsingher et al. 2022, λ_geom = 0.1):

* ``L_rgb = mean_r Σ_k |C_k(r) - Ĉ_k(r)|²``: squared colour error summed over the three
  channels and averaged over rays, in (colour units, [0, 1])², as the paper's
  ``Σ_r ||C(r) - Ĉ(r)||²`` per ray; ``PSNR = -10 log10(L_rgb / 3)`` (``mse``, the mean
  over channels too, is logged beside it). The vanilla field adds the same term for its
  coarse network (``rgb_coarse``), as NeRF does.
* ``L_depth = mean_r c(r) Huber_δd(D(r) - D̂(r))``: z-depth error in NeRF units (the
  MVS depth times the normalisation ``scale``), ``δd`` in NeRF units.
* ``L_norm = mean_r c(r) Σ_k Huber_δn(N_k(r) - N̂_k(r))``: per-component error of the
  camera-frame normal (unitless), ``N`` the MVS normal, ``N̂ = R Σ w n``.
* ``Huber_δ(x) = x²/2`` for ``|x| ≤ δ``, ``δ(|x| - δ/2)`` beyond (torch's convention).
* Beyond the paper, for methods with a depth term: ``λ_free L_free``,
  ``L_free = mean_r c(r) Σ_{i: t_i < (1 - m) D(r)} w_i``, the weight a ray puts in front
  of its MVS depth less a margin ``m`` (``--free-margin``), i.e. ``1 - T`` there: the
  line of sight to a confident depth is empty (Urban Radiance Fields' empty-space
  term, with the weights' sum instead of their squares). ``L_depth`` on ``D̂ = Σ w t``
  alone is met by weight spread evenly around ``D``, the haze of short runs; this
  term takes the part in front away. Bounded by ``c`` per ray, so a wrong prior
  competes with the colour term instead of overruling it.
* Beyond the paper, off by default, for the fast field only: ``λ_dist L_dist`` with
  ``L_dist`` mip-NeRF 360's distortion loss averaged over rays (NeRF units of length),
  against floaters (:func:`~mvgnerf.nerf.rendering.distortion_packed`). With the
  earlier cube-shaped field box it helped ``mvg-nerf``'s test views, but rgb-only
  ``nerf`` collapsed with it (``--lambda-dist`` in ``mvgnerf train --help``).

Every term is a per-ray quantity averaged over the rays of the batch. The paper writes
sums over the rays; the means here differ from them by the batch size alone, the same
factor for every term, so ``λ_geom`` balances them exactly as in the paper and does not
depend on the batch size. (Before this followed the paper, ``L_rgb`` also averaged over
the channels, which weighted geometry 3x more than ``λ_geom`` says.) Units: ``L_rgb``
colour², ``L_depth`` NeRF length² inside ``δd`` (length beyond), ``L_norm`` unitless.
Rays without an MVS estimate (depth 0, or a non-finite value) get ``c = 0``; so do
rays without a normal estimate (a zero vector in the normal map) in ``L_norm``.

Methods (``--method``):

========================  ===========  =============  ===================================
method                    depth term   normal term    confidence c
========================  ===========  =============  ===================================
``nerf``                  no           no             —
``nerf-depth``            yes          no             MVS confidence map
``mvg-nerf``              yes          yes            MVS confidence map
``mvg-nerf-noconf``       yes          yes            1 wherever a depth prior exists
``mvg-nerf-binary``       yes          yes            the confidence map, expected binary
``mvg-sdf``               yes          yes            MVS confidence map, + eikonal term
========================  ===========  =============  ===================================

``mvg-sdf`` (beyond the paper) reads the fast field's log-density as a signed distance,
VolSDF's Laplace density written in log space: outside a surface VolSDF has
``σ = (1/2β) exp(-s/β)``, so ``s = -β (log σ + log 2β)``, and the loss adds
``λ_eik L_eik``, ``L_eik = mean (|∇s| - 1)² = mean (β |∇ log σ| - 1)²`` over the points
where the normals are taken (the heaviest samples of the rays with priors, central
differences of ``log σ`` from the same six densities, so it costs no evaluations). The
surface ``s = 0`` is the density level ``1/(2β)`` (50 at ``β = 0.01``, the paper's τ).
Inside, ``σ`` keeps growing as ``exp`` (VolSDF's saturates), which only opaque points see.

Each method declares the priors it reads (:attr:`Method.priors`,
:attr:`Method.confidence_mode`): ``mvg-nerf`` and ``nerf-depth`` the reprojection
confidence ``stereo/confidence_maps/``, ``mvg-nerf-binary`` the binary maps of
``mvgnerf confidence --mode binary`` in ``stereo/confidence_maps_binary/``, so no
method trains on maps made for another (a warning says when binary maps are not 0/1).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch


@dataclass(frozen=True)
class Method:
    name: str
    depth: bool  # use L_depth
    normal: bool  # use L_norm
    confidence: str  # "map", "ones" or "binary"; unused without geometric terms
    label: str  # the method's name in tables
    eikonal: bool = False  # add L_eik on the log-density read as a signed distance (mvg-sdf)

    @property
    def geometric(self) -> bool:
        return self.depth or self.normal

    @property
    def confidence_mode(self) -> str | None:
        """Which confidence maps the method reads (``mvgnerf confidence --mode``), None: none."""
        if not self.geometric or self.confidence == "ones":
            return None
        return {"map": "reprojection", "binary": "binary"}[self.confidence]

    @property
    def priors(self) -> tuple[str, ...]:
        """The MVS priors the method needs: ``depth``, ``normal``, ``confidence``."""
        return tuple(k for k, need in (("depth", self.depth), ("normal", self.normal),
                                       ("confidence", self.confidence_mode is not None)) if need)


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("nerf", False, False, "map", "NeRF (rgb only)"),
        Method("nerf-depth", True, False, "map", "NeRF + depth"),
        Method("mvg-nerf", True, True, "map", "MVG-NeRF"),
        Method("mvg-nerf-noconf", True, True, "ones", "MVG-NeRF, c = 1"),
        Method("mvg-nerf-binary", True, True, "binary", "MVG-NeRF, binary c"),
        Method("mvg-sdf", True, True, "map", "MVG-NeRF as an SDF (beyond the paper)", eikonal=True),
    )
}


MethodName = Literal[tuple(METHODS)]  # type: ignore[valid-type]  # --method's choices, from METHODS


def huber(x: torch.Tensor, delta: float) -> torch.Tensor:
    """Elementwise Huber: ``x²/2`` inside ``[-δ, δ]``, ``δ(|x| - δ/2)`` outside."""
    a = x.abs()
    return torch.where(a <= delta, 0.5 * x * x, delta * (a - 0.5 * delta))


def ray_confidence(
    method: Method,
    prior_depth: torch.Tensor,  # [R] NeRF units, 0 = none
    confidence: torch.Tensor | None,  # [R] in [0, 1] or None
) -> torch.Tensor:
    """The per-ray weight ``c [R]`` of the geometric terms for ``method``."""
    has = torch.isfinite(prior_depth) & (prior_depth > 0)
    if method.confidence == "ones" or confidence is None:
        c = torch.ones_like(prior_depth)
    else:
        c = torch.nan_to_num(confidence, nan=0.0).clamp(0.0, 1.0)
    return torch.where(has, c, torch.zeros_like(c))


def rgb_loss(
    rgb: torch.Tensor,  # [R, 3] rendered
    target: torch.Tensor,  # [R, 3]
) -> torch.Tensor:
    """``L_rgb = mean_r Σ_k |C_k - Ĉ_k|²``: summed over channels, averaged over rays."""
    return ((rgb - target) ** 2).sum(dim=-1).mean()


def mvg_losses(
    pred: dict[str, torch.Tensor],
    batch: dict[str, torch.Tensor],
    method: Method,
    lambda_geom: float = 0.1,
    delta_depth: float = 0.05,
    delta_normal: float = 0.1,
    lambda_dist: float = 0.0,
    lambda_eikonal: float = 0.0,
    lambda_free: float = 0.0,
) -> dict[str, torch.Tensor]:
    """The named loss terms, their weighted ``total`` (see the module docstring) and
    ``mse`` (detached, ``L_rgb / 3``: the colour error per channel, for the PSNR).

    ``pred``: ``rgb [R, 3]``, optionally ``rgb_coarse [R, 3]``, ``depth [R]``,
    ``normal [R, 3]`` (camera frame). ``batch``: ``rgb [R, 3]`` and, for geometric
    methods, ``depth [R]`` (NeRF units), ``normal [R, 3]``, ``confidence [R]``.
    """
    losses: dict[str, torch.Tensor] = {"rgb": rgb_loss(pred["rgb"], batch["rgb"])}
    losses["mse"] = losses["rgb"].detach() / 3.0  # per channel: the PSNR's
    total = losses["rgb"]
    if "rgb_coarse" in pred:
        losses["rgb_coarse"] = rgb_loss(pred["rgb_coarse"], batch["rgb"])
        total = total + losses["rgb_coarse"]
    if method.geometric:
        prior_depth = batch["depth"]
        c = ray_confidence(method, prior_depth, batch.get("confidence"))
        geom = torch.zeros((), device=total.device, dtype=total.dtype)
        if method.depth:
            err = torch.where(c > 0, prior_depth - pred["depth"], torch.zeros_like(c))
            losses["depth"] = (c * huber(err, delta_depth)).mean()
            geom = geom + losses["depth"]
        if method.normal:
            # rays whose normal map has no estimate (a zero vector) get c = 0 for this term
            cn = c * (batch["normal"].norm(dim=-1) > 0.5)
            err = torch.where((cn > 0)[:, None], batch["normal"] - pred["normal"], torch.zeros_like(pred["normal"]))
            losses["normal"] = (cn * huber(err, delta_normal).sum(dim=-1)).mean()
            geom = geom + losses["normal"]
        total = total + lambda_geom * geom
        if lambda_free > 0 and method.depth and "free_mass" in pred:
            losses["free"] = (c * pred["free_mass"]).mean()
            total = total + lambda_free * losses["free"]
    if method.eikonal and "eikonal" in pred:
        losses["eikonal"] = pred["eikonal"]
        total = total + lambda_eikonal * losses["eikonal"]
    if lambda_dist > 0 and "distortion" in pred:
        losses["distortion"] = pred["distortion"].mean()
        total = total + lambda_dist * losses["distortion"]
    losses["total"] = total
    return losses


def psnr(mse: torch.Tensor | float) -> float:
    """``-10 log10(mse)`` for colours in [0, 1]."""
    mse = float(mse)
    return float("inf") if mse <= 0 else -10.0 * torch.log10(torch.tensor(mse)).item()
