"""Training losses of the two-character model, InterGen's (docs/METHOD.md, "Losses"), and two
terms on the motion as scenes decode it.

All terms compare the predicted clean window with the true one. The geometric terms work on
de-normalised positions (metres) and apply only to samples with diffusion step ``t <= t_max``
(700), where the prediction is close enough to a body for geometry to mean something. A sample
that continues a clean observed prefix (what every scene clip is) may get its own gate and
distance-map threshold (``LossWeights.observed_t_max``, ``observed_distance_map_threshold_m``;
unset by default, which is InterGen's loss): beside a clean prefix even the prediction from pure
noise is a body, and its partner distance is what a chain of clips compounds.

InterGen's geometric terms all read the *position* channel. Scenes read a clip from its
*velocity* channel, integrated from the last observed frame (``SamplerConfig.decode``), and
that channel then gets only the feature MSE. The two ``integrated*`` terms train it as scenes
use it: positions integrated from the predicted velocities, from the true first frame, compared
with the true positions (joint error, and the two-person distance map). Both are off (weight 0)
by default, which is InterGen's loss.
"""

from __future__ import annotations

import dataclasses
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mcia import representation as rep
from mcia.data.skeleton import BONES, FOOT_JOINTS


@dataclasses.dataclass(frozen=True)
class LossWeights:
    """The loss terms' weights: InterGen's, and the integrated terms (off)."""

    mse: float = 1.0  # the normalised features' MSE
    velocity: float = 30.0  # the position channel's frame-to-frame differences (m^2)
    bone_length: float = 10.0  # bone lengths of the position channel (m^2)
    foot_skating: float = 30.0  # planted feet's speed in the position channel (m^2)
    distance_map: float = 3.0  # two-person joint distance map of the position channel (m^2)
    relative_facing: float = 0.01  # B's facing relative to A's, (cos, sin)
    distance_map_threshold_m: float = 1.0  # distance-map entries count where the truth is closer
    t_max: int = 700  # the geometric terms count for diffusion steps t <= t_max
    # Positions integrated from the predicted velocities (what scenes decode) against the true
    # positions: the joint error (m^2) and the distance map's (the same threshold). 0 = InterGen's.
    integrated: float = 0.0
    integrated_distance_map: float = 0.0
    # Samples that continue a clean observed prefix (``diffusion_loss(observed=...)``, what every
    # scene clip is): their own gate and distance-map threshold. None = the same as the others'.
    observed_t_max: int | None = None
    observed_distance_map_threshold_m: float | None = None

    def __post_init__(self):
        bad = {k: v for k, v in dataclasses.asdict(self).items() if v is not None and v < 0}
        if bad:
            raise ValueError(f"LossWeights: weights must be >= 0, got {bad}")


class LossTerms(NamedTuple):
    total: jax.Array
    mse: jax.Array
    velocity: jax.Array
    bone_length: jax.Array
    foot_skating: jax.Array
    distance_map: jax.Array
    relative_facing: jax.Array
    integrated: jax.Array
    integrated_distance_map: jax.Array


# NumPy, not jnp: nothing may touch JAX's backend at import (jax.distributed starts first).
_CHILD = np.array([c for c, _ in BONES])
_PARENT = np.array([p for _, p in BONES])


def cross_distance_map(positions: jax.Array) -> jax.Array:
    """Joint-to-joint distances between the two persons. [..., 2, F, 22, 3] -> [..., F, 22, 22]."""
    a = positions[..., 0, :, :, None, :]
    b = positions[..., 1, :, None, :, :]
    return jnp.sqrt(jnp.sum((a - b) ** 2, axis=-1) + 1e-8)


def relative_facing(positions: jax.Array) -> jax.Array:
    """Relative facing of B with respect to A as (cos, sin). [..., 2, F, 22, 3] -> [..., F, 2]."""
    fa = rep.facing_direction(positions[..., 0, :, :, :])
    fb = rep.facing_direction(positions[..., 1, :, :, :])
    cos = jnp.sum(fa * fb, axis=-1)
    sin = fa[..., 2] * fb[..., 0] - fa[..., 0] * fb[..., 2]
    return jnp.stack([cos, sin], axis=-1)


def integrate(start: jax.Array, velocities: jax.Array) -> jax.Array:
    """Positions from a start pose and per-frame velocities, ``p[0] = start``,
    ``p[f] = start + v[0] + ... + v[f-1]``. ``start [..., J, 3]``, ``velocities [..., F, J, 3]``
    -> ``[..., F, J, 3]`` (the last frame's velocity is not used)."""
    steps = jnp.cumsum(velocities[..., :-1, :, :], axis=-3)
    return jnp.concatenate([start[..., None, :, :], start[..., None, :, :] + steps], axis=-3)


def _masked_mean(x: jax.Array, weight: jax.Array) -> jax.Array:
    return jnp.sum(x * weight) / jnp.maximum(jnp.sum(weight), 1.0)


def diffusion_loss(pred: jax.Array, target: jax.Array, t: jax.Array, stats: rep.NormStats,
                   weights: LossWeights = LossWeights(), feature_mask: jax.Array | None = None,
                   observed: jax.Array | None = None) -> LossTerms:
    """InterGen's loss on a batch.

    Args:
      pred, target: normalised windows [B, 2, F, 262].
      t: diffusion steps [B].
      stats: normalisation statistics of the training split.
      feature_mask: optional validity of the target's features, broadcastable to [B, 2, F, 262]
        ([262], or [B, 1, F, 262] for per-frame validity): 1 where the source has the feature.
        Masked features add nothing to the MSE; geometric terms skip joints whose positions are
        masked (velocity, bones, feet, distance map) and frames where a person is masked (facing);
        the integrated terms skip a joint from its first masked frame on.
      observed: optional [B] bool, the samples whose input had a clean observed prefix; they use
        ``weights.observed_t_max`` and ``weights.observed_distance_map_threshold_m`` where those are
        set (None: every sample uses ``t_max`` and ``distance_map_threshold_m``).
    """
    chex.assert_rank(pred, 4)
    chex.assert_equal_shape([pred, target])
    chex.assert_shape(t, (pred.shape[0],))
    obs = jnp.zeros(t.shape, bool) if observed is None else observed.astype(bool)
    chex.assert_shape(obs, t.shape)
    t_max = weights.t_max if weights.observed_t_max is None else jnp.where(obs, weights.observed_t_max, weights.t_max)
    threshold = (weights.distance_map_threshold_m if weights.observed_distance_map_threshold_m is None
                 else jnp.where(obs, weights.observed_distance_map_threshold_m,
                                weights.distance_map_threshold_m)[:, None, None, None])  # [B, 1, 1, 1]
    valid = jnp.ones_like(target) if feature_mask is None else jnp.broadcast_to(feature_mask, target.shape)
    mse = _masked_mean((pred - target) ** 2, valid)

    raw_p, raw_t = rep.denormalize(pred, stats), rep.denormalize(target, stats)
    pos_p = rep.features_to_positions(raw_p)  # [B, 2, F, 22, 3]
    pos_t = rep.features_to_positions(raw_t)
    geom = (t <= t_max).astype(pred.dtype)  # [B]
    g_frames = geom[:, None, None]  # broadcast over persons, frames
    pos_valid = valid[..., rep.POSITIONS].reshape(pos_t.shape).min(axis=-1)  # [B, 2, F, 22]

    vel_p = pos_p[:, :, 1:] - pos_p[:, :, :-1]
    vel_t = pos_t[:, :, 1:] - pos_t[:, :, :-1]
    vel_w = g_frames[..., None] * pos_valid[:, :, 1:] * pos_valid[:, :, :-1]
    velocity = _masked_mean(jnp.sum((vel_p - vel_t) ** 2, axis=-1), vel_w)

    bone_w = g_frames[..., None] * pos_valid[..., _CHILD] * pos_valid[..., _PARENT]
    bone = _masked_mean((rep.bone_lengths(pos_p) - rep.bone_lengths(pos_t)) ** 2, bone_w)

    # Foot skating: predicted foot velocity where the true window says the foot is planted.
    contact = raw_t[..., rep.CONTACTS][:, :, :-1] > 0.5  # [B, 2, F-1, 4]
    foot_vel = vel_p[:, :, :, FOOT_JOINTS]  # [B, 2, F-1, 4, 3]
    foot_w = contact * g_frames[..., None] * pos_valid[:, :, 1:, FOOT_JOINTS]
    foot = _masked_mean(jnp.sum(foot_vel**2, axis=-1), foot_w)

    dm_p = cross_distance_map(pos_p)  # [B, F, 22, 22]
    dm_t = cross_distance_map(pos_t)
    pv = pos_valid[:, 0, :, :, None] * pos_valid[:, 1, :, None, :]
    dm_w = (dm_t < threshold) * geom[:, None, None, None] * pv
    dmap = _masked_mean((dm_p - dm_t) ** 2, dm_w)

    both_valid = pos_valid[:, 0].min(axis=-1) * pos_valid[:, 1].min(axis=-1)  # [B, F]
    face_w = jnp.broadcast_to((geom[:, None] * both_valid)[..., None], (pred.shape[0], pred.shape[2], 2))
    facing = _masked_mean((relative_facing(pos_p) - relative_facing(pos_t)) ** 2, face_w)

    # The velocity channel as scenes read it: integrated from the true first frame. A joint's
    # integrated frame f needs the velocities of frames 0..f-1, so it counts while all are real.
    pos_i = integrate(pos_t[:, :, 0], rep.features_to_velocities(raw_p))
    int_valid = pos_valid if feature_mask is None else jnp.cumprod(pos_valid, axis=2)  # [B, 2, F, 22]
    integ = _masked_mean(jnp.sum((pos_i - pos_t) ** 2, axis=-1), g_frames[..., None] * int_valid)
    dm_i = cross_distance_map(pos_i)
    iv = int_valid[:, 0, :, :, None] * int_valid[:, 1, :, None, :]
    int_dmap = _masked_mean((dm_i - dm_t) ** 2, (dm_t < threshold)
                            * geom[:, None, None, None] * iv)

    total = (weights.mse * mse + weights.velocity * velocity + weights.bone_length * bone
             + weights.foot_skating * foot + weights.distance_map * dmap + weights.relative_facing * facing
             + weights.integrated * integ + weights.integrated_distance_map * int_dmap)
    return LossTerms(total, mse, velocity, bone, foot, dmap, facing, integ, int_dmap)
