"""Motion-quality metrics on joint positions (metres, y-up, floor at y = 0, 30 fps).

Pure ``jax.numpy``; every function jit-compiles and broadcasts over leading dims, so one call
scores a whole batch of windows ``[N, 2, frames, 22, 3]``. Positions are per frame, and every
velocity-like quantity here is **per frame** (m/frame, not m/s: multiply by ``FPS`` = 30 for
m/s), like the representation's velocities.

Definitions (what a number means):

- **foot skating**: the mean horizontal (xz) displacement per frame of the foot joints
  (ankles and toes, ``FOOT_JOINTS``) over the (frame, joint) pairs where the joint is in
  contact, i.e. below the foot-contact height threshold (0.12 m ankles, 0.05 m toes) at both ends
  of the step. The usual "a planted foot should not slide" measure of motion generation papers;
  the contact is by height only (not by speed, which would hide the sliding it measures).
- **bone-length error**: mean absolute deviation of the 21 bone lengths from a reference.
- **partner hip distance**: pelvis-to-pelvis distance on the ground plane (x, z).
- **penetration share**: share of frames whose partner hip distance is below 0.2 m (two
  bodies cannot stand that close without passing through each other).
- **jerk**: FlowMDM's convention (docs/METHOD.md, Evaluation): third finite difference of the
  positions per frame, no division by dt; per frame the max over joints of its L1 norm
  ``|jx| + |jy| + |jz|``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mcia.data.skeleton import FOOT_HEIGHT_THRESHOLDS, FOOT_JOINTS, NUM_JOINTS, PELVIS
from mcia.representation import bone_lengths  # re-exported: metrics and losses share one definition

PENETRATION_THRESHOLD_M = 0.2

_GROUND = np.array([0, 2])  # x, z


def _check_motion(positions: jax.Array, name: str, min_frames: int = 1) -> jax.Array:
    """``[..., frames, 22, 3]`` with at least ``min_frames`` frames, or ValueError."""
    positions = jnp.asarray(positions)
    if positions.ndim < 3 or positions.shape[-2:] != (NUM_JOINTS, 3) or positions.shape[-3] < min_frames:
        raise ValueError(
            f"{name}: positions must be [..., frames >= {min_frames}, {NUM_JOINTS}, 3], got {positions.shape}"
        )
    return positions


def _check_pair(positions: jax.Array, name: str) -> jax.Array:
    """``[..., 2, frames, 22, 3]``, or ValueError."""
    positions = _check_motion(positions, name)
    if positions.ndim < 4 or positions.shape[-4] != 2:
        raise ValueError(f"{name}: positions must be [..., 2, frames, {NUM_JOINTS}, 3], got {positions.shape}")
    return positions


def _safe_norm(x: jax.Array) -> jax.Array:
    """Euclidean norm over the last axis with a finite gradient at 0 (for use in guidance)."""
    sq = jnp.sum(jnp.square(x), axis=-1)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def _masked_mean(values: jax.Array, weights: jax.Array, axis) -> jax.Array:
    """Weighted mean over ``axis``; 0 where the weights sum to 0."""
    total = jnp.sum(weights, axis=axis)
    return jnp.sum(values * weights, axis=axis) / jnp.maximum(total, 1e-12) * (total > 0)


# ----------------------------------------------------------------------------- feet


def foot_slides(positions: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Per-step horizontal foot displacement and contact.

    positions ``[..., F, 22, 3]`` -> ``(slide [..., F-1, 4], contact [..., F-1, 4])``: for each
    step ``f -> f+1`` and foot joint (l ankle, l toe, r ankle, r toe), the xz displacement in
    metres and 1.0 where the joint is below its height threshold at both frames. Pool several
    windows with ``sum(slide * contact) / sum(contact)``.
    """
    positions = _check_motion(positions, "foot_slides", min_frames=2)
    feet = positions[..., FOOT_JOINTS, :]  # [..., F, 4, 3]
    step = feet[..., 1:, :, :] - feet[..., :-1, :, :]
    slide = _safe_norm(step[..., _GROUND])
    low = feet[..., 1] < jnp.asarray(FOOT_HEIGHT_THRESHOLDS, positions.dtype)  # [..., F, 4]
    contact = jnp.logical_and(low[..., 1:, :], low[..., :-1, :]).astype(positions.dtype)
    return slide, contact


def foot_skating(positions: jax.Array) -> jax.Array:
    """Mean horizontal speed (m/frame) of foot joints in contact: ``[..., F, 22, 3] -> [...]``.

    0 for a sequence in which no foot touches the ground. See the module docstring.
    """
    slide, contact = foot_slides(positions)
    return _masked_mean(slide, contact, axis=(-2, -1))


# ----------------------------------------------------------------------------- skeleton


def bone_length_error(positions: jax.Array, reference_lengths: jax.Array) -> jax.Array:
    """Mean |bone length − reference| in metres over frames and bones: ``[..., F, 22, 3] -> [...]``.

    ``reference_lengths``: ``[21]``, or ``[..., 21]`` matching the leading dims (one skeleton per
    sequence, e.g. per person).
    """
    positions = _check_motion(positions, "bone_length_error")
    reference = jnp.asarray(reference_lengths, positions.dtype)
    if reference.ndim < 1 or reference.shape[-1] != NUM_JOINTS - 1:
        raise ValueError(f"bone_length_error: reference_lengths must be [..., {NUM_JOINTS - 1}], got {reference.shape}")
    error = jnp.abs(bone_lengths(positions) - reference[..., None, :])  # [..., F, 21]
    return jnp.mean(error, axis=(-2, -1))


# ----------------------------------------------------------------------------- partners


def partner_hip_distance(positions: jax.Array) -> jax.Array:
    """Horizontal pelvis distance of the two partners: ``[..., 2, F, 22, 3] -> [..., F]`` metres."""
    positions = _check_pair(positions, "partner_hip_distance")
    hips = positions[..., PELVIS, :][..., _GROUND]  # [..., 2, F, 2]
    return _safe_norm(hips[..., 0, :, :] - hips[..., 1, :, :])


def penetration_share(positions: jax.Array, threshold: float = PENETRATION_THRESHOLD_M) -> jax.Array:
    """Share of frames with partner hip distance below ``threshold`` (m): ``[..., 2, F, 22, 3] -> [...]``."""
    close = partner_hip_distance(positions) < threshold
    return jnp.mean(close.astype(jnp.float32), axis=-1)


# ----------------------------------------------------------------------------- jerk


def jerk_curve(positions: jax.Array) -> jax.Array:
    """Per-frame jerk (FlowMDM): ``[..., F, 22, 3] -> [..., F-3]``.

    ``j[f] = p[f+3] − 3 p[f+2] + 3 p[f+1] − p[f]`` (no division by dt), then per frame the max
    over joints of ``|jx| + |jy| + |jz|``. Entry ``f`` covers frames ``f .. f+3``.
    """
    positions = _check_motion(positions, "jerk_curve", min_frames=4)
    jerk = (
        positions[..., 3:, :, :]
        - 3.0 * positions[..., 2:-1, :, :]
        + 3.0 * positions[..., 1:-2, :, :]
        - positions[..., :-3, :, :]
    )
    return jnp.max(jnp.sum(jnp.abs(jerk), axis=-1), axis=-1)


def mean_jerk(positions: jax.Array) -> jax.Array:
    """Mean over frames of :func:`jerk_curve`: ``[..., F, 22, 3] -> [...]`` metres per frame³."""
    return jnp.mean(jerk_curve(positions), axis=-1)


def check_finite(values: jax.Array, name: str) -> None:
    """Raise ValueError when ``values`` (a concrete array) holds NaN or inf."""
    values = np.asarray(values)
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{name}: {int((~np.isfinite(values)).sum())} non-finite values of {values.size}")


__all__ = [
    "PENETRATION_THRESHOLD_M",
    "bone_length_error",
    "bone_lengths",
    "check_finite",
    "foot_skating",
    "foot_slides",
    "jerk_curve",
    "mean_jerk",
    "partner_hip_distance",
    "penetration_share",
]
