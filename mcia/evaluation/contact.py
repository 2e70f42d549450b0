"""Body contact: a capsule model of the 22-joint body and the depth two bodies interpenetrate.

Pure ``jax.numpy``; every function jit-compiles. Positions are metres, y-up.

The body is 21 capsules, one per bone (parent joint -> child joint, ``skeleton.BONES``), each
with a radius. The radii are fixed anthropometric girths of a body of nominal size
(``NOMINAL_RADII_M``, for a leg-plus-spine-plus-head chain of ``NOMINAL_SCALE_M``) scaled by the
measured size of the data's bodies (:func:`body_scale`, :func:`bone_radii`): joint positions
carry no surface, so the girths are assumed and only the size is measured. There is no hand
capsule (the wrist is the last joint).

Two capsules interpenetrate by ``max(0, r_a + r_b - d)`` with ``d`` the closest distance of their
segments (:func:`segment_distance`); two bodies by the deepest such pair (:func:`body_depth`).
In a scene every real character is measured each frame against the characters who are not its
partner and, separately, against its partner (:func:`scene_contact`); :func:`contact_summary`
reports the share of those (character, frame) samples deeper than ``DEPTH_THRESHOLD_M`` and the
mean depth (collision depth, as Xu et al. report it).
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mcia.data.skeleton import BONES, NUM_JOINTS, SMPL_JOINT_NAMES

DEPTH_THRESHOLD_M = 0.02
NUM_SEGMENTS = len(BONES)
SEGMENT_CHILD = np.array([c for c, _ in BONES], np.int32)
SEGMENT_PARENT = np.array([p for _, p in BONES], np.int32)

# Capsule radius (m) of the bone ending at each child joint, for a body of NOMINAL_SCALE_M:
# half a typical mean girth / breadth of that body part.
_NOMINAL_RADIUS_BY_CHILD = {
    "left_hip": 0.09, "right_hip": 0.09, "spine1": 0.11, "left_knee": 0.075, "right_knee": 0.075,
    "spine2": 0.11, "left_ankle": 0.05, "right_ankle": 0.05, "spine3": 0.12, "left_foot": 0.04,
    "right_foot": 0.04, "neck": 0.06, "left_collar": 0.06, "right_collar": 0.06, "head": 0.10,
    "left_shoulder": 0.05, "right_shoulder": 0.05, "left_elbow": 0.045, "right_elbow": 0.045,
    "left_wrist": 0.035, "right_wrist": 0.035,
}
NOMINAL_RADII_M = np.array([_NOMINAL_RADIUS_BY_CHILD[SMPL_JOINT_NAMES[c]] for c in SEGMENT_CHILD], np.float32)
# Body size: the chain ankle-knee-hip (left) + pelvis-spine1-spine2-spine3-neck-head.
_SCALE_CHAIN = ((7, 4), (4, 1), (3, 0), (6, 3), (9, 6), (12, 9), (15, 12))
NOMINAL_SCALE_M = 1.37  # that chain on an average adult SMPL body (about 1.7 m tall)


def body_scale(positions) -> float:
    """Median over frames and persons of the size chain of ``[..., F, 22, 3]`` (metres, on host)."""
    p = np.asarray(positions, np.float64)
    if p.ndim < 3 or p.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"body_scale: positions must be [..., frames, {NUM_JOINTS}, 3], got {p.shape}")
    chain = sum(np.linalg.norm(p[..., a, :] - p[..., b, :], axis=-1) for a, b in _SCALE_CHAIN)
    return float(np.median(chain))


def bone_radii(positions) -> np.ndarray:
    """Capsule radii ``[21]`` (m) for bodies of the size measured in ``positions [..., F, 22, 3]``."""
    return (NOMINAL_RADII_M * (body_scale(positions) / NOMINAL_SCALE_M)).astype(np.float32)


def segments(positions: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``[..., 22, 3]`` -> (starts ``[..., 21, 3]`` at the parent joints, ends ``[..., 21, 3]``)."""
    return positions[..., SEGMENT_PARENT, :], positions[..., SEGMENT_CHILD, :]


def segment_distance(p1: jax.Array, q1: jax.Array, p2: jax.Array, q2: jax.Array, eps: float = 1e-9) -> jax.Array:
    """Closest distance between segments ``p1 q1`` and ``p2 q2``: ``[..., 3]`` each -> ``[...]``.

    The closest points ``p1 + s d1`` and ``p2 + t d2`` with ``s, t`` in [0, 1]: ``s`` from the
    unclamped lines' solution clamped, ``t`` from ``s``, then ``s`` again from the clamped ``t``
    (exact for segments; degenerate segments are points).
    """
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a = jnp.sum(d1 * d1, -1)
    e = jnp.sum(d2 * d2, -1)
    f = jnp.sum(d2 * r, -1)
    c = jnp.sum(d1 * r, -1)
    b = jnp.sum(d1 * d2, -1)
    denom = a * e - b * b
    safe = lambda x: jnp.where(x > eps, x, 1.0)  # noqa: E731
    s = jnp.where(denom > eps * jnp.maximum(a * e, eps), jnp.clip((b * f - c * e) / safe(denom), 0.0, 1.0), 0.0)
    t = jnp.where(e > eps, (b * s + f) / safe(e), 0.0)
    t = jnp.clip(t, 0.0, 1.0)
    s = jnp.where(a > eps, jnp.clip((b * t - c) / safe(a), 0.0, 1.0), 0.0)
    gap = (p1 + s[..., None] * d1) - (p2 + t[..., None] * d2)
    return jnp.sqrt(jnp.sum(gap * gap, -1) + 1e-12)


def body_depth(body_a: jax.Array, body_b: jax.Array, radii: jax.Array) -> jax.Array:
    """Deepest capsule interpenetration (m, >= 0) of two bodies ``[..., 22, 3]`` -> ``[...]``; radii ``[21]``."""
    chex.assert_shape(radii, (NUM_SEGMENTS,))
    pa, qa = segments(body_a)
    pb, qb = segments(body_b)
    d = segment_distance(pa[..., :, None, :], qa[..., :, None, :], pb[..., None, :, :], qb[..., None, :, :])
    depth = radii[:, None] + radii[None, :] - d  # [..., 21, 21]
    return jnp.maximum(jnp.max(depth, axis=(-2, -1)), 0.0)


def pair_depth(pair: jax.Array, radii: jax.Array) -> jax.Array:
    """Partners' interpenetration per frame: ``[..., 2, F, 22, 3]`` -> ``[..., F]`` metres."""
    if pair.ndim < 4 or pair.shape[-4] != 2 or pair.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"pair_depth: pair must be [..., 2, frames, {NUM_JOINTS}, 3], got {pair.shape}")
    return body_depth(pair[..., 0, :, :, :], pair[..., 1, :, :, :], jnp.asarray(radii, pair.dtype))


class ContactDepths(NamedTuple):
    """Per (character, frame) deepest interpenetration and which samples count."""

    non_partner: jax.Array  # [C, F] metres, deepest against any real non-partner
    partner: jax.Array  # [C, F] metres, against its partner
    non_partner_weight: jax.Array  # [C, F] 1 where the character is real and has a real non-partner
    partner_weight: jax.Array  # [C, F] 1 where the character and its partner are real


def scene_contact(positions: jax.Array, partner: jax.Array, real: jax.Array, radii: jax.Array) -> ContactDepths:
    """Contact depths of a scene.

    positions ``[C, F, 22, 3]``, partner ``[F, C]`` (-1 single), real ``[C]`` or ``[F, C]``,
    radii ``[21]``. Frames are scanned one at a time (memory ``[C (C-1) / 2, 21, 21]``).
    """
    chex.assert_rank(positions, 4)
    c, f = positions.shape[:2]
    chex.assert_shape(partner, (f, c))
    radii = jnp.asarray(radii, positions.dtype)
    ii, jj = np.triu_indices(c, k=1)  # unordered pairs
    incidence = np.zeros((c, len(ii)), np.float32)
    incidence[ii, np.arange(len(ii))] = 1.0
    incidence[jj, np.arange(len(ii))] = 1.0

    def frame_depths(frame):  # [C, 22, 3] -> [P]
        return body_depth(frame[ii], frame[jj], radii)

    depth = jax.lax.map(frame_depths, jnp.moveaxis(positions, 1, 0)).T  # [P, F]
    r = jnp.broadcast_to((jnp.asarray(real) > 0).astype(positions.dtype), (f, c)).T  # [C, F]
    both = r[ii] * r[jj]  # [P, F]
    partners = (partner.T[ii] == jj[:, None]).astype(positions.dtype)  # [P, F]
    inc = jnp.asarray(incidence)[:, :, None]  # [C, P, 1]
    np_w = both * (1.0 - partners)
    p_w = both * partners
    return ContactDepths(
        non_partner=jnp.max(inc * (depth * np_w)[None], axis=1),
        partner=jnp.max(inc * (depth * p_w)[None], axis=1),
        non_partner_weight=(jnp.max(inc * np_w[None], axis=1) * r),
        partner_weight=(jnp.max(inc * p_w[None], axis=1) * r),
    )


def contact_summary(depth: jax.Array, weight: jax.Array, threshold: float = DEPTH_THRESHOLD_M) -> tuple[jax.Array, jax.Array]:
    """-> (share of weighted samples deeper than ``threshold``, mean depth in metres); 0 with no samples."""
    total = jnp.maximum(jnp.sum(weight), 1.0)
    return jnp.sum((depth > threshold) * weight) / total, jnp.sum(depth * weight) / total


__all__ = [
    "DEPTH_THRESHOLD_M", "NOMINAL_RADII_M", "NOMINAL_SCALE_M", "ContactDepths", "body_depth", "body_scale",
    "bone_radii", "contact_summary", "pair_depth", "scene_contact", "segment_distance", "segments",
]
