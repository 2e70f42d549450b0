"""How well a generated clip continues its observed prefix: seam jump and seam jerk.

Every clip of a scene continues the previous one: frames ``0 .. seam - 1`` are observed (given
to the sampler), frames ``seam ..`` are generated. A model that continues well puts its first
generated frame where the motion was going; these numbers say by how much it misses. All are
on joint positions (metres, y-up, 30 fps), per frame like :mod:`motion_metrics`, and are
measured the same way on real windows at the same frame (the data's values, the reference).

Definitions:

- **pelvis seam jump** (m): the 3-D distance the pelvis moves from the last observed frame
  ``seam - 1`` to the first generated frame ``seam``. The data's pelvis moves ~0.017 m a frame.
- **body seam jump** (m): the same step averaged over the 22 joints.
- **seam jerk window**: the per-frame jerk curve (:func:`motion_metrics.jerk_curve`, FlowMDM's
  third difference, max over joints of the L1 norm) cut out around the seam: entries
  ``seam - 2 - half .. seam - 2 + half``, the centre one (``seam - 2``) covering frames
  ``seam - 2 .. seam + 1``, so every entry whose four frames straddle the seam is inside.
  This is the scene evaluation's transition window (``episodes.seam_windows``) on one clip.
- **raw seam jerk peak**: the peak over the window of the jerk curve averaged over all
  sequences (windows x persons) — the scene's TS computed on inpainted windows, with no seam
  blending ("raw").

Realism of the generated frames (FID_k, FID_g) is :mod:`mcia.evaluation.realism`'s.

The array functions are pure ``jax.numpy``, jit-compile (``seam`` and ``half`` static) and
broadcast over leading dims; :func:`summarize` pools them on the host.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from mcia.data.skeleton import PELVIS
from mcia.evaluation.motion_metrics import _check_motion, jerk_curve

SEAM_HALF = 8  # jerk entries each side of the seam's centre entry (fits a 10-frame prefix)


def _check_seam(positions: jax.Array, seam: int, name: str) -> jax.Array:
    """``[..., F, 22, 3]`` with ``1 <= seam < F``, or ValueError."""
    positions = _check_motion(positions, name, min_frames=2)
    frames = positions.shape[-3]
    if not isinstance(seam, (int, np.integer)) or not 1 <= seam < frames:
        raise ValueError(f"{name}: seam (first generated frame) must be an int in [1, {frames - 1}], got {seam!r}")
    return positions


def _norm(x: jax.Array) -> jax.Array:
    return jnp.sqrt(jnp.sum(jnp.square(x), axis=-1))


@partial(jax.jit, static_argnames="seam")
def pelvis_seam_jump(positions: jax.Array, seam: int) -> jax.Array:
    """3-D pelvis step from frame ``seam - 1`` to ``seam``: ``[..., F, 22, 3] -> [...]`` metres."""
    positions = _check_seam(positions, seam, "pelvis_seam_jump")
    return _norm(positions[..., seam, PELVIS, :] - positions[..., seam - 1, PELVIS, :])


@partial(jax.jit, static_argnames="seam")
def body_seam_jump(positions: jax.Array, seam: int) -> jax.Array:
    """Mean over the 22 joints of the 3-D step from frame ``seam - 1`` to ``seam``:
    ``[..., F, 22, 3] -> [...]`` metres."""
    positions = _check_seam(positions, seam, "body_seam_jump")
    return jnp.mean(_norm(positions[..., seam, :, :] - positions[..., seam - 1, :, :]), axis=-1)


@partial(jax.jit, static_argnames=("seam", "half"))
def seam_jerk_window(positions: jax.Array, seam: int, half: int = SEAM_HALF) -> jax.Array:
    """The jerk curve around the seam: ``[..., F, 22, 3] -> [..., 2 half + 1]``.

    Entry ``k`` is ``jerk_curve[seam - 2 - half + k]``; entry ``half`` covers frames
    ``seam - 2 .. seam + 1``. The window must lie inside the curve (no clamping): ValueError
    otherwise, naming the largest ``half`` that fits.
    """
    positions = _check_seam(positions, seam, "seam_jerk_window")
    curve = jerk_curve(positions)  # [..., F - 3]
    first, last = seam - 2 - half, seam - 2 + half
    if half < 0 or first < 0 or last > curve.shape[-1] - 1:
        fits = min(seam - 2, curve.shape[-1] - 1 - (seam - 2))
        raise ValueError(
            f"seam_jerk_window: half {half} around seam {seam} leaves a {positions.shape[-3]}-frame "
            f"window (jerk entries 0..{curve.shape[-1] - 1}); at most half = {max(fits, -1)} fits"
        )
    return curve[..., first : last + 1]


def fitting_half(frames: int, seam: int, half: int = SEAM_HALF) -> int:
    """The largest jerk window half-width ``<= half`` that fits a ``frames``-frame window with
    its seam at ``seam`` (short prefixes or windows get a narrower window); ValueError if none."""
    fits = min(half, seam - 2, frames - 4 - (seam - 2))
    if fits < 0:
        raise ValueError(f"seam_jerk_window: no jerk window fits seam {seam} in {frames} frames (needs 2 <= seam <= frames - 2)")
    return fits


@partial(jax.jit, static_argnames=("seam", "half"))
def seam_scores(positions: jax.Array, seam: int, half: int = SEAM_HALF) -> dict:
    """All per-sequence seam numbers of ``[..., F, 22, 3]``: ``pelvis_jump [...]``,
    ``body_jump [...]`` (m) and ``jerk_window [..., 2 half + 1]``."""
    return {
        "pelvis_jump": pelvis_seam_jump(positions, seam),
        "body_jump": body_seam_jump(positions, seam),
        "jerk_window": seam_jerk_window(positions, seam, half),
    }


def summarize(scores: dict, weight: np.ndarray | None = None) -> dict:
    """Pool :func:`seam_scores` over sequences (host-side): medians of the jumps, the mean jerk
    window and its peak (the raw seam jerk peak). ``weight`` ``[...]`` (the scores' leading
    shape): 1 for sequences that have a seam, 0 for the rest (a virtual partner, never observed).
    """
    pelvis = np.asarray(scores["pelvis_jump"])
    window = np.asarray(scores["jerk_window"])
    w = np.ones(pelvis.shape, bool) if weight is None else np.broadcast_to(np.asarray(weight) > 0, pelvis.shape)
    if not w.any():
        raise ValueError("seams.summarize: no sequence has a seam (every weight is 0)")
    mean_window = window[w].mean(axis=0)  # [2 half + 1]
    return {
        "seam_jump_m": float(np.median(pelvis[w])),
        "seam_jump_body_m": float(np.median(np.asarray(scores["body_jump"])[w])),
        "seam_jump_p90_m": float(np.quantile(pelvis[w], 0.9)),
        "seam_jerk_peak": float(mean_window.max()),
        "seam_jerk_peak_offset": int(mean_window.argmax()) - (len(mean_window) - 1) // 2,
        "seam_jerk_window": np.round(mean_window, 5).tolist(),
        "sequences": int(w.sum()),
    }


__all__ = [
    "SEAM_HALF",
    "body_seam_jump",
    "fitting_half",
    "pelvis_seam_jump",
    "seam_jerk_window",
    "seam_scores",
    "summarize",
]
