"""Counter-based uniform draws: the same numbers in the C++ kernel and in torch, on any
device and for any thread count.

Draw ``k`` of counter ``c`` under ``seed`` is murmur3's 32-bit finaliser of
``(5 c + k) xor seed`` (mod 2^32); as a uniform it is ``(h >> 8) / 2^24`` in ``[0, 1)``,
exact in float32. Counters are cell indices (occupancy-grid updates) or flat sample
indices ``ray * S + i`` (stratified jitter); a fresh seed per use comes from the run's
torch generator, so runs stay seeded.
"""

from __future__ import annotations

import torch

_M32 = 0xFFFFFFFF


def _mul32(h: torch.Tensor, k: int) -> torch.Tensor:
    """``h * k mod 2^32`` for ``h < 2^32`` in int64 without overflow (16-bit halves of k)."""
    return (h * (k & 0xFFFF) + (((h * (k >> 16)) & 0xFFFF) << 16)) & _M32


def hash32(counter: torch.Tensor, seed: int, k: int) -> torch.Tensor:
    """Draw ``k`` of each counter as an int64 in ``[0, 2^32)``."""
    h = ((counter * 5 + k) & _M32) ^ (seed & _M32)
    h = h ^ (h >> 16)
    h = _mul32(h, 0x85EBCA6B)
    h = h ^ (h >> 13)
    h = _mul32(h, 0xC2B2AE35)
    return h ^ (h >> 16)


def uniform(counter: torch.Tensor, seed: int, k: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Draw ``k`` of each counter as a uniform in ``[0, 1)`` with 24 bits."""
    return (hash32(counter, seed, k) >> 8).to(dtype) * 2.0**-24


def new_seed(generator: torch.Generator | None, device: torch.device | str = "cpu") -> int:
    """A 31-bit seed from ``generator`` (the run's), for one use of the draws."""
    return int(torch.randint(0, 1 << 31, (1,), device=device, generator=generator))
