"""The seeded train/test split that every stage respects.

The split depends only on the set of image names, the test fraction and the seed,
not on the order the names arrive in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Split:
    train: tuple[str, ...]
    test: tuple[str, ...]
    seed: int
    test_fraction: float

    def to_dict(self) -> dict:
        return {
            "train": list(self.train),
            "test": list(self.test),
            "seed": self.seed,
            "test_fraction": self.test_fraction,
        }

    @staticmethod
    def from_dict(d: dict) -> "Split":
        return Split(tuple(d["train"]), tuple(d["test"]), int(d["seed"]), float(d["test_fraction"]))


def make_split(names: list[str] | tuple[str, ...], test_fraction: float = 0.1, seed: int = 0) -> Split:
    """Hold out ``round(test_fraction * n)`` images (at least one when n >= 2)."""
    if not 0.0 <= test_fraction < 1.0:
        raise ValueError(f"test_fraction must be in [0, 1), got {test_fraction}")
    ordered = sorted(set(names))
    if len(ordered) != len(names):
        raise ValueError("image names must be unique")
    n = len(ordered)
    n_test = int(round(test_fraction * n))
    if test_fraction > 0 and n >= 2:
        n_test = max(n_test, 1)
    n_test = min(n_test, n - 1) if n else 0
    perm = np.random.default_rng(seed).permutation(n)
    test = sorted(ordered[i] for i in perm[:n_test])
    train = sorted(ordered[i] for i in perm[n_test:])
    return Split(tuple(train), tuple(test), seed, test_fraction)
