"""The train/test split that every stage respects.

A seeded random split (:func:`make_split`) depends only on the set of image names, the
test fraction and the seed, not on the order the names arrive in. A capture that comes
with its own split (nerf-synthetic's ``transforms_train.json`` / ``transforms_test.json``)
keeps it (:func:`given_split`), and ``source`` says where it came from.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mvgnerf.errors import MvgnerfError


@dataclass(frozen=True)
class Split:
    train: tuple[str, ...]
    test: tuple[str, ...]
    seed: int
    test_fraction: float
    source: str | None = None  # None: seeded random; else where the given split came from

    def to_dict(self) -> dict:
        d = {
            "train": list(self.train),
            "test": list(self.test),
            "seed": self.seed,
            "test_fraction": self.test_fraction,
        }
        return d if self.source is None else {**d, "source": self.source}

    @staticmethod
    def from_dict(d: dict) -> "Split":
        return Split(tuple(d["train"]), tuple(d["test"]), int(d["seed"]), float(d["test_fraction"]), d.get("source"))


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


def given_split(names, train, test, source: str, seed: int = 0) -> Split:
    """The split a capture comes with, over the workspace's ``names``: every name in
    exactly one of ``train`` and ``test``, with at least one training view."""
    names, train, test = set(names), set(train), set(test)
    problems = []
    if train & test:
        problems.append(f"in both train and test: {', '.join(sorted(train & test)[:5])}")
    if (train | test) != names:
        missing, extra = sorted(names - train - test), sorted((train | test) - names)
        if missing:
            problems.append(f"in neither: {', '.join(missing[:5])}")
        if extra:
            problems.append(f"not among the views: {', '.join(extra[:5])}")
    if not train:
        problems.append("no training view")
    if problems:
        raise MvgnerfError(f"the split of {source} does not cover the views once each ({'; '.join(problems)})",
                           hint="list every image once, in the train or the test file")
    fraction = len(test) / len(names)
    return Split(tuple(sorted(train)), tuple(sorted(test)), seed, fraction, source)
