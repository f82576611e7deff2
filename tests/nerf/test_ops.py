"""Every kernel op of ``mvgnerf.nerf.ops`` against its pure-torch reference: values and
gradients, in the default (AVX2 where the CPU has it) and the portable scalar build."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import pytest
import torch

from mvgnerf.nerf import ops
from mvgnerf.nerf.draws import hash32
from mvgnerf.nerf.fields import FastField, spherical_harmonics
from mvgnerf.nerf.occupancy import OccupancyGrid
from mvgnerf.nerf.ops import composite, hash_mlp, march, normals, occupancy, sampling
from mvgnerf.nerf.rendering import ray_aabb, stratified_samples

needs_kernel = pytest.mark.skipif(ops.load_kernel() is None, reason="C++ kernel unavailable (no compiler)")

CASES = {}


def case(fn):
    """Registers ``case_<op>``: returns ``[(what, kernel value, reference value, relative tolerance)]``
    (tolerance 0: bit for bit)."""
    CASES[fn.__name__.removeprefix("case_")] = fn
    return fn


def _gen(seed):
    return torch.Generator().manual_seed(seed)


def _field(color_layers=1, seed=0) -> FastField:
    torch.manual_seed(seed)
    f = FastField(bound=1.5, levels=6, log2_table=10, base_resolution=4, finest_resolution=64, color_layers=color_layers)
    with torch.no_grad():
        f.table.uniform_(-1, 1)  # large features so every path carries signal
    return f


def _x01(n=700, seed=1):
    x = torch.rand(n, 3, generator=_gen(seed))
    x[:20] = x[:20].round()  # corners and faces of the box
    return x


def _grads(outputs, params, seed=5):
    """Gradients of a random weighted sum of ``outputs`` with respect to ``params``."""
    g = _gen(seed)
    loss = sum((o * torch.randn(o.shape, generator=g)).sum() for o in outputs)
    return torch.autograd.grad(loss, params)


def _values_and_grads(name, kernel_out, ref_out, params, tol):
    pairs = [(f"{name} output {i}", a.detach(), b.detach(), tol) for i, (a, b) in enumerate(zip(kernel_out, ref_out))]
    for i, (a, b) in enumerate(zip(_grads(kernel_out, params), _grads(ref_out, params))):
        pairs.append((f"{name} gradient of parameter {i}", a, b, 1e-4))
    return pairs


@case
def case_hash_encode():
    f = _field()
    with torch.no_grad():
        got = hash_mlp.hash_encode(_x01(), f.grid())
    return [("encoding", got, hash_mlp.hash_encode_torch(_x01(), f.table, f.resolutions, f.table_size), 1e-6)]


def _field_forward(color_layers, density_only):
    f = _field(color_layers)
    x01, sh = _x01(), spherical_harmonics(torch.randn(700, 3, generator=_gen(2)))
    dens, col = f._mlp(f.density_mlp), (None if density_only else f._mlp(f.color_mlp))
    params = [f.table, *dens.params(), *(col.params() if col else [])]
    k = hash_mlp.field_forward(x01, sh, f.grid(), dens, col)
    r = hash_mlp.field_forward_torch(x01, sh, f.grid(), dens, col)
    k, r = [v for v in k if v is not None], [v for v in r if v is not None]
    pairs = _values_and_grads("field", k, r, params, 1e-5)
    with torch.no_grad():  # inference: nothing saved, only what is returned
        ki = [v for v in hash_mlp.field_forward(x01, sh, f.grid(), dens, col) if v is not None]
    return pairs + [(f"no-grad output {i}", a, b.detach(), 1e-5) for i, (a, b) in enumerate(zip(ki, r))]


@case
def case_field_forward():
    return _field_forward(1, False)


@case
def case_field_forward_two_colour_layers():
    return _field_forward(2, False)


@case
def case_field_forward_density_only():
    return _field_forward(1, True)


def _dense_model(samples=128, round_width=16):
    from mvgnerf.nerf.model import ModelConfig, RadianceModel

    cfg = ModelConfig(field="fast", bound=1.5, levels=4, log2_table=10, finest_resolution=64, hidden=16,
                      samples=samples, early_stop=1e-3, early_stop_round=round_width)
    torch.manual_seed(0)
    model = RadianceModel(cfg)
    with torch.no_grad():  # a dense, varied field so that rays stop at different depths
        model.field.table.uniform_(-3.0, 3.0)
        model.field.density_mlp[-1].bias[0] = 2.0
    model.occupancy.binary = torch.rand(model.occupancy.binary.shape, generator=_gen(1)) > 0.3
    return model


def _rays(n, seed=1):
    g = _gen(seed)
    o = torch.randn(n, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, -3.0])
    d = torch.randn(n, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 1.0])
    d = d / d[:, 2:3]
    o[:20] += 5.0  # rays that miss the box: no samples
    return o, d


def _march(round_width=16, save=True):
    model = _dense_model(round_width=round_width)
    o, d = _rays(300)
    near, far, _ = ray_aabb(o, d, model.aabb, model.cfg.near_min)
    t = stratified_samples(near, far, model.cfg.samples, torch.rand(300, model.cfg.samples, generator=_gen(3)))
    args = (o, d, t, near, far, model.occupancy.binary, model.aabb)
    evaluator = model.field.density_evaluator()
    got = march.march(*args, evaluator, model.cfg.early_stop, round_width, save)
    ref = march.march_torch(*args, hash_mlp.DensityEvaluator(evaluator.grid, evaluator.mlp, kernel=False),
                            model.cfg.early_stop, round_width)
    return model, o, d, t, got, ref


@pytest.mark.parametrize("round_width", [16, 4])
@needs_kernel
def test_march_keeps_the_references_samples(round_width):
    """The kernel's march keeps the reference's samples with the same intervals (only
    ties at the early-stop threshold may differ); with and without saving its state."""
    model, _, _, t, got, ref = _march(round_width)
    assert 1000 < ref.idx.numel() < 0.5 * t.numel()  # kept and stopped samples
    common = torch.isin(got.idx, ref.idx)
    assert (~common).sum() + ref.idx.numel() - common.sum() <= 2
    assert torch.equal(got.delta[common], ref.delta[torch.isin(ref.idx, got.idx)])
    state = got.state
    assert state.stores[0].shape[0] > state.rows.numel() and not torch.equal(state.rows, torch.arange(state.rows.numel()))
    if round_width == 4:  # more evaluated samples than the store's first capacity (2 rounds' worth)
        assert state.stores[0].shape[0] > 2 * 300 * round_width
    _, _, _, _, unsaved, _ = _march(round_width, save=False)
    assert torch.equal(unsaved.idx, got.idx) and torch.equal(unsaved.delta, got.delta)
    assert torch.equal(unsaved.state.x01, state.x01) and torch.equal(unsaved.state.inside, state.inside)
    assert unsaved.state.stores == [] and unsaved.state.rows.numel() == 0
    _, _, _, _, last, _ = _march(round_width, save=march.SAVE_LAST)  # rendering's: the last layer's input only
    assert torch.equal(last.idx, got.idx) and torch.equal(last.state.rows, state.rows)
    assert torch.equal(last.state.stores[-1], state.stores[-1])
    assert all(a.shape == (0, b.shape[1]) for a, b in zip(last.state.stores[:-1], state.stores[:-1]))


@needs_kernel
def test_head_forward_after_saving_only_the_last_layer_is_the_same():
    """Rendering's march (``SAVE_LAST``) gives head_forward what training's does: the same
    colour and density at the kept points, bit for bit."""
    model, _, d, t, got, _ = _march(16)
    _, _, _, _, last, _ = _march(16, save=march.SAVE_LAST)
    f = model.field
    ray = got.idx // t.shape[1]
    sh = spherical_harmonics(d)
    with torch.no_grad():
        full = hash_mlp.head_forward(got.state, sh, ray, f.grid(), f._mlp(f.density_mlp), f._mlp(f.color_mlp))
        part = hash_mlp.head_forward(last.state, sh, ray, f.grid(), f._mlp(f.density_mlp), f._mlp(f.color_mlp))
    assert got.idx.numel() > 1000
    assert torch.equal(full[0], part[0]) and torch.equal(full[1], part[1])


@case
def case_march():
    _, _, _, _, got, ref = _march(16)
    common = torch.isin(ref.idx, got.idx)
    assert common.float().mean() > 0.999
    return [("kept samples", got.idx[torch.isin(got.idx, ref.idx)], ref.idx[common], 0),
            ("intervals", got.delta[torch.isin(got.idx, ref.idx)], ref.delta[common], 0)]


@case
def case_head_forward():
    """The field after the march's saved density pass against the whole reference field
    at the kept points: the same function of the parameters, values and gradients."""
    model, o, d, t, got, _ = _march(16)
    f = model.field
    ray = got.idx // t.shape[1]
    sh = spherical_harmonics(d)
    dens, col = f._mlp(f.density_mlp), f._mlp(f.color_mlp)
    k = hash_mlp.head_forward(got.state, sh, ray, f.grid(), dens, col)
    s, c = hash_mlp.field_forward_torch(got.state.x01, sh[ray], f.grid(), dens, col)
    pairs = _values_and_grads("head", k, (s * got.state.inside, c), [f.table, *dens.params(), *col.params()], 1e-5)
    with torch.no_grad():
        k0 = hash_mlp.head_forward(got.state, sh, ray, f.grid(), dens, col)
    return pairs + [("no-grad sigma", k0[0], pairs[0][2], 1e-5), ("no-grad rgb", k0[1], pairs[1][2], 1e-5)]


@case
def case_density_evaluator():
    f = _field()
    ev = f.density_evaluator()
    with torch.no_grad():
        return [("sigma", ev(_x01()), hash_mlp.DensityEvaluator(ev.grid, ev.mlp, kernel=False)(_x01()), 1e-5)]


@case
def case_occupancy_mask():
    grid = OccupancyGrid(torch.tensor([[-1.0, -1.2, -0.8], [1.0, 1.2, 0.8]]), resolution=16)
    grid.binary = torch.rand(16**3, generator=_gen(0)) > 0.5
    o, d = _rays(200)
    t = torch.sort(torch.rand(200, 64, generator=_gen(2)) * 6.0, dim=-1).values
    return [("mask", occupancy.occupancy_mask(o, d, t, grid.binary, grid.aabb),
             occupancy.occupancy_mask_torch(o, d, t, grid.binary, grid.aabb), 0)]


def _grid_state(resolution=24):
    g = _gen(3)
    occs = torch.rand(resolution**3, generator=g) * 4.0
    occs[torch.rand(resolution**3, generator=g) < 0.2] = -1.0  # unseen cells
    return occs, occs > 1.0


@case
def case_occupancy_update():
    """occupancy_select (visited cells decay in place; points) and occupancy_finish (max, threshold)."""
    aabb = torch.tensor([[-1.0, -0.5, -0.7], [1.0, 0.5, 0.7]])
    out = []
    for fns in ((occupancy.occupancy_select, occupancy.occupancy_finish),
                (occupancy.occupancy_select_torch, occupancy.occupancy_finish_torch)):
        occs, binary = _grid_state()
        idx, x = fns[0](occs, binary, aabb, 1 << 22, 1 << 23, 12345, 0.9, 3.0)
        new = (x * 3).cos().abs().sum(-1)
        out.append((idx, x, occs.clone(), fns[1](occs, idx, new, 2.0), occs))
    assert len(out[0][0]) > 1000
    names = ("cells", "points", "decayed", "binary", "updated")
    return [(n, a, b, 0) for n, a, b in zip(names, out[0], out[1])]


def _packed(R=60, seed=0):
    g = _gen(seed)
    counts = torch.randint(0, 12, (R,), generator=g)
    ray = torch.repeat_interleave(torch.arange(R), counts)
    N = ray.numel()
    sigma = (torch.rand(N, generator=g) * 4.0).requires_grad_(True)
    rgb = torch.rand(N, 3, generator=g).requires_grad_(True)
    deltas = torch.rand(N, generator=g) * 0.3
    t = torch.rand(N, generator=g) * 3.0
    return sigma, rgb, deltas, t, ray, R


@case
def case_composite():
    sigma, rgb, deltas, t, ray, R = _packed()
    k = composite.composite_packed(sigma, rgb, deltas, t, ray, R)
    r = composite.composite_packed_torch(sigma, rgb, deltas, t, ray, R)
    return _values_and_grads("composite", k, r, [sigma, rgb], 1e-5)


@case
def case_top_weights():
    sigma, _, _, _, ray, R = _packed(seed=2)
    w = sigma.detach() / 4.0
    use = torch.rand(R, generator=_gen(4)) > 0.3
    out = []
    for k, u in ((3, None), (1, use), (20, use)):
        out.append((f"k={k}", normals.top_weights(w, ray, R, k, 0.1, u), normals.top_weights_torch(w, ray, R, k, 0.1, u), 0))
    return out


@case
def case_fd_points():
    x = torch.rand(300, 3, generator=_gen(6)) * 3.2 - 1.6  # some within h of a face, some outside
    aabb = torch.tensor([[-1.5, -1.0, -1.5], [1.5, 1.0, 1.5]])
    k, r = normals.fd_points(x, 0.05, aabb), normals.fd_points_torch(x, 0.05, aabb)
    return [("x01", k[0], r[0], 0), ("inside", k[1], r[1], 0)]


@case
def case_stratified():
    near = torch.rand(500, generator=_gen(7))
    far = near + torch.rand(500, generator=_gen(8)) * 3.0
    return [("t", sampling.stratified(near, far, 64, 99), sampling.stratified_torch(near, far, 64, 99), 0)]


# ------------------------------------------------ chunks with no sample at all
# A render chunk whose rays all miss the box, or cross only empty cells, keeps no sample:
# every op must then return its empty (or all-zero per ray) result, as its reference does.


def _missing_rays(model, how):
    """Rays of the dense model with no kept sample: through an all-empty grid, or beside the box."""
    o, d = _rays(300)
    if how == "outside":
        o = o + torch.tensor([0.0, 8.0, 0.0])  # beside the box: near == far
    else:
        model.occupancy.binary = torch.zeros_like(model.occupancy.binary)
    near, far, _ = ray_aabb(o, d, model.aabb, model.cfg.near_min)
    t = stratified_samples(near, far, model.cfg.samples, torch.rand(300, model.cfg.samples, generator=_gen(3)))
    return o, d, t, near, far


@needs_kernel
@pytest.mark.parametrize("save", [False, march.SAVE_LAST, True], ids=["none", "last", "all"])
@pytest.mark.parametrize("how", ["empty-grid", "outside"])
def test_march_with_no_sample_keeps_nothing(how, save):
    """The kernel's march (its state too) and the reference keep no sample; the saved
    stores are empty with the density layers' widths."""
    model = _dense_model()
    o, d, t, near, far = _missing_rays(model, how)
    args = (o, d, t, near, far, model.occupancy.binary, model.aabb)
    evaluator = model.field.density_evaluator()
    got = march.march(*args, evaluator, model.cfg.early_stop, 16, save)
    ref = march.march_torch(*args, hash_mlp.DensityEvaluator(evaluator.grid, evaluator.mlp, kernel=False),
                            model.cfg.early_stop, 16)
    for m in (got, ref):
        assert m.idx.shape == (0,) and m.idx.dtype == torch.int64 and m.delta.shape == (0,)
    st = got.state
    assert st.x01.shape == (0, 3) and st.inside.shape == (0,) and st.rows.shape == (0,)
    widths = [layer.shape[1] for layer in evaluator.mlp.weights]  # each density layer's input width
    if save:
        assert [tuple(s.shape) for s in st.stores] == [(0, w) for w in widths]
    else:
        assert st.stores == []


@needs_kernel
@pytest.mark.parametrize("grad", [False, True])
def test_head_forward_and_composite_of_no_sample_give_the_background(grad):
    """After an empty march: no sample's colour (and gradients of zeros), opacity 0 on
    every ray, the same as the references; the backward runs."""
    model = _dense_model()
    o, d, t, near, far = _missing_rays(model, "empty-grid")
    f = model.field
    with torch.no_grad():
        got = march.march(o, d, t, near, far, model.occupancy.binary, model.aabb, f.density_evaluator(),
                          model.cfg.early_stop, 16, march.SAVE_ALL if grad else march.SAVE_LAST)
    ray = got.idx // t.shape[1]
    sh = spherical_harmonics(d)
    dens, col = f._mlp(f.density_mlp), f._mlp(f.color_mlp)
    with torch.set_grad_enabled(grad):
        sigma, rgb = hash_mlp.head_forward(got.state, sh, ray, f.grid(), dens, col)
        s_ref, c_ref = hash_mlp.field_forward_torch(got.state.x01, sh[ray], f.grid(), dens, col)
        assert sigma.shape == s_ref.shape == (0,) and rgb.shape == c_ref.shape == (0, 3)
        t_k = t.reshape(-1)[got.idx]
        k = composite.composite_packed(sigma, rgb, got.delta, t_k, ray, 300)
        r = composite.composite_packed_torch(s_ref, c_ref, got.delta, t_k, ray, 300)
    for a, b, shape in zip(k, r, [(300, 3), (300,), (300,), (0,)]):
        assert a.shape == b.shape == shape and torch.equal(a.detach(), b.detach()) and not a.detach().any()
    if grad:
        params = [f.table, *dens.params(), *col.params()]
        for a, b in zip(_grads(k[:3], params), _grads(r[:3], params)):
            assert torch.equal(a, b) and not a.any()


@needs_kernel
def test_the_other_ops_of_no_sample_return_empty_results():
    """top_weights, fd_points, field_forward, hash_encode and the occupancy ops on zero
    samples or rays, against their references."""
    f = _field()
    none3, none_ray = torch.zeros(0, 3), torch.zeros(0, dtype=torch.int64)
    use = torch.ones(5, dtype=torch.bool)
    for u in (None, use):
        got = normals.top_weights(torch.zeros(0), none_ray, 5, 3, 0.1, u)
        assert torch.equal(got, normals.top_weights_torch(torch.zeros(0), none_ray, 5, 3, 0.1, u)) and got.shape == (0,)
    aabb = torch.tensor([[-1.5, -1.0, -1.5], [1.5, 1.0, 1.5]])
    for a, b in zip(normals.fd_points(none3, 0.05, aabb), normals.fd_points_torch(none3, 0.05, aabb)):
        assert a.shape == b.shape and a.shape[0] == 0 and a.dtype == b.dtype
    with torch.no_grad():
        enc = hash_mlp.hash_encode(none3, f.grid())
    assert enc.shape == hash_mlp.hash_encode_torch(none3, f.table, f.resolutions, f.table_size).shape
    dens, col = f._mlp(f.density_mlp), f._mlp(f.color_mlp)
    sh = torch.zeros(0, 16)
    k = hash_mlp.field_forward(none3, sh, f.grid(), dens, col)
    r = hash_mlp.field_forward_torch(none3, sh, f.grid(), dens, col)
    assert [v.shape for v in k] == [v.shape for v in r] == [(0,), (0, 3)]
    params = [f.table, *dens.params(), *col.params()]
    assert all(not g.any() for g in _grads(k, params))
    with torch.no_grad():
        assert hash_mlp.field_forward(none3, None, f.grid(), dens, None)[0].shape == (0,)
    grid = OccupancyGrid(aabb, resolution=8)
    t0 = torch.zeros(0, 16)
    assert occupancy.occupancy_mask(none3, none3, t0, grid.binary, grid.aabb).shape == (0, 16)
    empty = torch.zeros(8**3, dtype=torch.bool)
    o, d = _rays(50)
    t = torch.sort(torch.rand(50, 16, generator=_gen(2)) * 6.0, dim=-1).values
    assert not occupancy.occupancy_mask(o, d, t, empty, grid.aabb).any()
    occs = torch.rand(8**3, generator=_gen(4))
    for finish in (occupancy.occupancy_finish, occupancy.occupancy_finish_torch):
        a = occs.clone()
        assert torch.equal(finish(a, none_ray, torch.zeros(0), 2.0), occupancy.occupancy_finish_torch(occs.clone(), none_ray, torch.zeros(0), 2.0))
        assert torch.equal(a, occs)
    near = torch.zeros(0)
    assert sampling.stratified(near, near, 8, 1).shape == sampling.stratified_torch(near, near, 8, 1).shape == (0, 8)


@needs_kernel
@pytest.mark.parametrize("op", sorted(CASES))
def test_kernel_matches_its_reference(op):
    for what, got, want, tol in CASES[op]():
        assert got.shape == want.shape and got.dtype == want.dtype, (what, got.shape, want.shape)
        if tol == 0:
            assert torch.equal(got, want), what
        else:
            scale = want.abs().max().clamp_min(1e-6)
            assert (got - want).abs().max() <= tol * scale, (what, float((got - want).abs().max() / scale))


def test_every_op_has_a_case():
    """Each op the kernel registers is exercised above (a new op needs its case)."""
    if ops.load_kernel() is None:
        pytest.skip("C++ kernel unavailable (no compiler)")
    registered = {line.split('"')[1].split("(")[0] for line in (ops.CSRC / "register.cpp").read_text().splitlines()
                  if 'm.def("' in line}
    covered = {"field_forward", "field_backward", "head_forward", "hash_encode", "march", "occupancy_mask",
               "occupancy_select", "occupancy_finish", "composite_forward", "composite_backward", "top_weights",
               "fd_points", "stratified"}
    assert registered == covered
    assert {"hash_encode", "field_forward", "head_forward", "march", "occupancy_mask", "occupancy_update",
            "composite", "top_weights", "fd_points", "stratified"} <= set(CASES)


def test_kernel_builds_where_a_compiler_is_found():
    """The kernel tests skip without the kernel: where a compiler exists, a kernel that
    fails to compile must fail here instead of silently skipping them."""
    if os.environ.get("MVGNERF_NO_EXT", "") not in ("", "0") or shutil.which(os.environ.get("CXX", "g++")) is None:
        pytest.skip("no compiler, or the kernel is disabled")
    assert ops.load_kernel() is not None, ops.kernel_status()


def test_dispatch_takes_the_reference_off_the_cpu_or_float32():
    x = torch.zeros(3, 3)
    assert ops.use_kernel(x, None) == (ops.load_kernel() is not None)
    assert not ops.use_kernel(x.double())
    assert not ops.use_kernel(x, torch.zeros(2, device="meta"))
    assert hash32(torch.arange(3), 1, 0).dtype == torch.int64  # the draws the sampling references use


@needs_kernel
@pytest.mark.skipif("-mavx2" not in ops.extra_flags(), reason="the default build is already the scalar one")
def test_portable_scalar_build_matches_the_references():
    """This module again in a fresh process with the kernel built without AVX2 (its portable loops)."""
    env = dict(os.environ, MVGNERF_EXT_NO_AVX2="1")
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", __file__, "-k",
                           "kernel_matches or march_keeps"], env=env, capture_output=True, text=True)
    assert proc.returncode == 0 and " passed" in proc.stdout and "skipped" not in proc.stdout, proc.stdout[-3000:]
