"""Counter-based draws against a plain-integer murmur3 finaliser."""

from __future__ import annotations

import torch

from mvgnerf.nerf.draws import hash32, uniform


def _fmix32(h: int) -> int:
    h ^= h >> 16
    h = (h * 0x85EBCA6B) & 0xFFFFFFFF
    h ^= h >> 13
    h = (h * 0xC2B2AE35) & 0xFFFFFFFF
    return h ^ (h >> 16)


def test_hash32_is_murmur3s_finaliser_of_the_counter():
    counters = torch.tensor([0, 1, 2, 12345, 2**31 - 1, 2**32 + 5, 858_993_459])
    for seed in (0, 7, 2**31 - 1):
        for k in (0, 3):
            got = hash32(counters, seed, k).tolist()
            ref = [_fmix32(((5 * c + k) & 0xFFFFFFFF) ^ seed) for c in counters.tolist()]
            assert got == ref


def test_uniform_draws_are_uniform_and_differ_by_stream():
    c = torch.arange(200_000)
    u0, u1 = uniform(c, 5, 0), uniform(c, 5, 1)
    assert u0.dtype == torch.float32 and 0 <= u0.min() and u0.max() < 1
    assert abs(u0.mean().item() - 0.5) < 0.005 and abs(u0.var().item() - 1 / 12) < 0.002
    hist = torch.histc(u0, bins=10, min=0, max=1) / len(c)
    assert torch.all((hist - 0.1).abs() < 0.005)
    assert abs(torch.corrcoef(torch.stack([u0, u1]))[0, 1].item()) < 0.01
    assert abs(torch.corrcoef(torch.stack([u0[:-1], u0[1:]]))[0, 1].item()) < 0.01
