"""Scene-level metrics: hip distance, non-partner closeness, partner changes (docs/METHOD.md,
Evaluation).

All take real characters only: virtual partners never reach a scene's output, and imaginary
slots are excluded through ``real``. Hips are measured on the ground plane (x, z), as the
guidance measures them.
"""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp

from mcia.data.skeleton import PELVIS

CLOSE_THRESHOLD_M = 0.3


def pairwise_hip_distances(positions: jax.Array) -> jax.Array:
    """``[C, F, 22, 3]`` -> ``[C, C, F]`` horizontal pelvis distances."""
    chex.assert_rank(positions, 4)
    hips = positions[:, :, PELVIS][..., jnp.array([0, 2])]  # [C, F, 2]
    d = hips[:, None] - hips[None, :]
    return jnp.sqrt(jnp.sum(d**2, axis=-1) + 1e-12)


def _real_pairs(real: jax.Array, frames: int) -> jax.Array:
    """Weights ``[C, C, F]`` of unordered real pairs i < j: ``real`` is ``[C]`` (the same in every
    frame) or ``[F, C]`` (characters joining or leaving during the motion)."""
    r = real.astype(jnp.float32)
    r = jnp.broadcast_to(r, (frames, r.shape[-1])).T  # [C, F]
    upper = jnp.triu(jnp.ones((r.shape[0], r.shape[0])), k=1)
    return upper[:, :, None] * r[:, None, :] * r[None, :, :]


def hip_distance(positions: jax.Array, real: jax.Array) -> jax.Array:
    """HD, the paper's eq. (17): ``2 / (N (N-1) F) sum_f sum_{i<j} |h_i[f] - h_j[f]|`` over real
    characters.

    positions ``[C, F, 22, 3]``, real ``[C]`` or ``[F, C]`` -> scalar (metres)."""
    d = pairwise_hip_distances(positions)
    w = _real_pairs(real, d.shape[-1])
    return jnp.sum(d * w) / jnp.maximum(jnp.sum(w), 1.0)


def partner_mask(partner: jax.Array) -> jax.Array:
    """Per-frame partner tables ``[F, C]`` (-1 = single) -> ``[C, C, F]`` 1 where i, j are partners."""
    c = partner.shape[-1]
    same = partner.T[:, None, :] == jnp.arange(c)[None, :, None]  # [C(i), C(j), F]: partner[i] == j
    return same.astype(jnp.float32)


def non_partner_close_share(positions: jax.Array, partner: jax.Array, real: jax.Array,
                            threshold: float = CLOSE_THRESHOLD_M) -> jax.Array:
    """Share of non-partner (pair, frame) samples of real characters with hip distance below
    ``threshold``. positions ``[C, F, 22, 3]``, partner ``[F, C]``, real ``[C]`` or ``[F, C]`` -> scalar."""
    d = pairwise_hip_distances(positions)
    w = _real_pairs(real, d.shape[-1]) * (1.0 - partner_mask(partner))
    return jnp.sum((d < threshold) * w) / jnp.maximum(jnp.sum(w), 1.0)


def distance_samples(positions: jax.Array, partner: jax.Array, real: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """All real (pair, frame) hip distances with their partner flag, for density plots.
    real ``[C]`` or ``[F, C]``. -> (distances ``[C, C, F]``, is_partner ``[C, C, F]``, weight
    ``[C, C, F]`` (real i<j))."""
    d = pairwise_hip_distances(positions)
    w = _real_pairs(real, d.shape[-1])
    return d, partner_mask(partner), w


def new_pairs(partner: jax.Array, real: jax.Array) -> jax.Array:
    """Number of pairs formed that did not exist in the clip before.

    partner ``[T, C]`` per clip -> scalar int (over clips 1..T-1)."""
    c = partner.shape[-1]
    idx = jnp.arange(c)
    now = (partner[1:] > idx[None]) & (partner[1:] >= 0)  # count each pair once (i < partner)
    before = jnp.take_along_axis(partner[:-1], jnp.maximum(partner[1:], 0), axis=1) == idx[None]
    formed = now & ~before & (real[None] > 0)
    return jnp.sum(formed)
