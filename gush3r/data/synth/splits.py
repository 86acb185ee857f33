"""Train / val / test splits of the synthetic data as disjoint ranges of seeds.

| split | seeds |
|---|---|
| ``train`` | ``[0, 1_000_000)`` |
| ``val`` | ``[1_000_000, 1_100_000)`` |
| ``test`` | ``[1_100_000, 1_200_000)`` |

A sequence is fully determined by its seed (and the generator version and settings), so the
splits never share a scene, a camera path or a person.
"""

from __future__ import annotations

__all__ = ["SPLIT_SEEDS", "split_of_seed", "split_seed"]

SPLIT_SEEDS: dict[str, tuple[int, int]] = {
    "train": (0, 1_000_000),
    "val": (1_000_000, 1_100_000),
    "test": (1_100_000, 1_200_000),
}


def split_seed(split: str, index: int) -> int:
    """The seed of sequence ``index`` (0-based) of ``split``."""
    if split not in SPLIT_SEEDS:
        raise ValueError(f"split must be one of {tuple(SPLIT_SEEDS)}, got {split!r}")
    if isinstance(index, bool) or not isinstance(index, int):
        raise TypeError(f"index must be an int, got {index!r}")
    lo, hi = SPLIT_SEEDS[split]
    if not 0 <= index < hi - lo:
        raise ValueError(f"split {split!r} has {hi - lo} seeds; index {index} is out of range")
    return lo + index


def split_of_seed(seed: int) -> str | None:
    """The split whose range holds ``seed``, or None."""
    for name, (lo, hi) in SPLIT_SEEDS.items():
        if lo <= seed < hi:
            return name
    return None
