"""Paired statistics for the tables: every method runs on the same seed keys, so a claim is
tested on the per-seed differences, not on two means.

:func:`paired_bootstrap` gives the mean per-seed difference ``a - b`` and its percentile
bootstrap interval (seeds resampled with replacement, numpy, seeded, so the same numbers give
the same interval). :func:`claim` turns that into a table entry: the claim *holds* only when the
whole interval lies on the claimed side of 0; otherwise it is "not shown".
"""

from __future__ import annotations

import numpy as np

DIRECTIONS = ("less", "greater")


def _paired(a, b, name: str) -> np.ndarray:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.ndim != 1 or a.shape != b.shape or len(a) < 2:
        raise ValueError(f"{name}: need two paired per-seed vectors [K >= 2] of one length, got {a.shape} and {b.shape}")
    d = a - b
    if not np.all(np.isfinite(d)):
        raise ValueError(f"{name}: {int((~np.isfinite(d)).sum())} non-finite per-seed differences")
    return d


def paired_bootstrap(a, b, level: float = 0.95, resamples: int = 10000, seed: int = 0) -> tuple[float, float, float]:
    """Mean of ``a - b`` over paired seeds ``[K]`` and its ``level`` percentile bootstrap interval.

    -> ``(difference, lo, hi)``.
    """
    if not 0.0 < level < 1.0 or resamples < 100:
        raise ValueError(f"paired_bootstrap: level in (0, 1) and resamples >= 100 needed, got {level}, {resamples}")
    d = _paired(a, b, "paired_bootstrap")
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), size=(resamples, len(d)))].mean(axis=1)
    lo, hi = np.quantile(means, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return float(d.mean()), float(lo), float(hi)


def claim(text: str, characters: int, a, b, direction: str, level: float = 0.95, resamples: int = 10000,
          seed: int = 0) -> dict:
    """A claim "a < b" (``direction="less"``) or "a > b" (``"greater"``) on paired seeds ``[K]``.

    -> ``{claim, characters, difference, ci95: [lo, hi], holds, seeds}``; ``holds`` is True only
    when the interval excludes 0 on the claimed side.
    """
    if direction not in DIRECTIONS:
        raise ValueError(f"claim {text!r}: direction must be one of {DIRECTIONS}, got {direction!r}")
    diff, lo, hi = paired_bootstrap(a, b, level, resamples, seed)
    holds = hi < 0.0 if direction == "less" else lo > 0.0
    return {"claim": text, "characters": int(characters), "difference": diff, "ci95": [lo, hi],
            "holds": bool(holds), "seeds": int(len(np.asarray(a)))}


def verdict(entry: dict) -> str:
    """One word for a table: "holds" or "not shown"."""
    return "holds" if entry["holds"] else "not shown"


__all__ = ["DIRECTIONS", "claim", "paired_bootstrap", "verdict"]
