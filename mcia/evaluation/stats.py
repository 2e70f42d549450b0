"""Paired statistics for the tables: every method runs on the same seed keys, so a claim is
tested on the per-seed differences, not on two means.

:func:`paired_bootstrap` gives the mean per-seed difference ``a - b`` and its percentile
bootstrap interval (seeds resampled with replacement, numpy, seeded, so the same numbers give
the same interval). :func:`claim` turns that into a table entry: the claim *holds* only when the
whole interval lies on the claimed side of 0; otherwise it is "not shown". :func:`statistic_claim`
does the same for a statistic pooled over seeds (a peak of a mean curve, an FID), resampling
the paired seeds.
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


def bootstrap_indices(seeds: int, resamples: int = 2000, seed: int = 0) -> np.ndarray:
    """``[resamples, seeds]`` seed indices drawn with replacement (the same draw for every method)."""
    if seeds < 2 or resamples < 100:
        raise ValueError(f"bootstrap_indices: need >= 2 seeds and >= 100 resamples, got {seeds}, {resamples}")
    return np.random.default_rng(seed).integers(0, seeds, size=(resamples, seeds))


def statistic_claim(text: str, characters: int, statistic, a, b, direction: str, level: float = 0.95,
                    resamples: int = 2000, seed: int = 0) -> dict:
    """A claim on a pooled statistic of two methods run on the same seeds.

    ``a``, ``b``: per-seed arrays (or tuples of arrays) with a leading ``[K]`` seed axis;
    ``statistic``: per-seed values of one method -> a float (e.g. the peak of the mean seam jerk
    curve over those seeds, or an FID from pooled feature moments). The difference is
    ``statistic(a) - statistic(b)``; its interval comes from resampling the seed indices,
    the same indices for both methods (paired). -> the :func:`claim` entry.
    """
    if direction not in DIRECTIONS:
        raise ValueError(f"claim {text!r}: direction must be one of {DIRECTIONS}, got {direction!r}")
    a = a if isinstance(a, tuple) else (a,)
    b = b if isinstance(b, tuple) else (b,)
    k = len(np.asarray(a[0]))
    if any(len(np.asarray(x)) != k for x in a + b):
        raise ValueError(f"claim {text!r}: every per-seed array needs the same {k} seeds")
    take = lambda xs, i: tuple(np.asarray(x)[i] for x in xs)  # noqa: E731
    diff = float(statistic(*a) - statistic(*b))
    reps = np.array([statistic(*take(a, i)) - statistic(*take(b, i)) for i in bootstrap_indices(k, resamples, seed)])
    if not np.all(np.isfinite(reps)) or not np.isfinite(diff):
        raise ValueError(f"claim {text!r}: non-finite statistic")
    lo, hi = np.quantile(reps, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    holds = hi < 0.0 if direction == "less" else lo > 0.0
    return {"claim": text, "characters": int(characters), "difference": diff, "ci95": [float(lo), float(hi)],
            "holds": bool(holds), "seeds": int(k)}


def verdict(entry: dict) -> str:
    """One word for a table: "holds" or "not shown"."""
    return "holds" if entry["holds"] else "not shown"


__all__ = ["DIRECTIONS", "bootstrap_indices", "claim", "paired_bootstrap", "statistic_claim", "verdict"]
