"""Does generated motion still look like the data? Dance-generation realism metrics.

Pure ``jax.numpy``; every feature function jit-compiles and broadcasts over leading dims.
Positions are metres, y-up, floor at y = 0, ``FPS`` = 30 frames a second.

Definitions (ours, after Bailando / AIST++ and EDGE; the numbers are not comparable with theirs,
which are on SMPL bodies of other data):

- **kinetic features** (:func:`kinetic_features`, 66 a person-window): per joint, the mean over
  the window of the horizontal kinetic energy ``0.5 |v_xz|^2``, the vertical kinetic energy
  ``0.5 v_y^2`` (unit mass, v in m/s) and the mean acceleration magnitude (m/s², AIST++'s
  "energy expenditure" term). All three are invariant to where on the floor and in which
  direction the person stands, so world-placed scene clips compare with canonical data windows.
- **geometric features** (:func:`geometric_features`, ``len(GEOMETRIC_NAMES)`` = 20 a
  person-window): pose relations in the spirit of Müller et al.'s relational features, in the
  body's own frame (pelvis origin, facing forward, y up), each averaged over the window's frames
  (a boolean relation becomes the share of frames it holds): hands in front of the body and
  raised above the neck, hands out to the side, wrist height over the pelvis, elbow and knee
  bends (cosine of the joint angle), which foot is in front, feet off the floor, feet and hands
  apart, torso lean, head forward of the neck, pelvis height.
- **interaction features** (:func:`interaction_features`, 16 a pair-window): per frame the
  partners' hip distance (xz), the cosine between their facings, how much each faces the other
  (sorted, so the two persons' order does not matter), the same-side wrist distances and the
  cross-side ones (sorted); the window's mean and standard deviation of each of the 8.
- **FID**: the Fréchet distance between Gaussian fits of generated and reference features
  (:func:`frechet_distance`), both normalised by the reference set's per-feature mean and
  standard deviation as Bailando does (:func:`normalised_stats`). ``FID_k``, ``FID_g`` and
  ``FID_i`` use the kinetic, geometric and interaction features.
- **PFC** (:func:`physical_foot_contact`): EDGE's physical foot contact score. Per frame, the
  root's acceleration (its upward part clipped at 0: falling needs no foot, pushing up does)
  scaled by its peak over the window, times the slower foot joint's horizontal speed (m/frame)
  of the left foot, times that of the right foot: a body that accelerates must have a foot
  planted. The window's mean, times 10⁴ as EDGE reports it. Lower is better.

Feature statistics can be pooled over batches (:func:`moment_sums`, :func:`stats_from_moments`),
so a jitted evaluation returns per-seed sums and the FID is finished on host.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mcia import representation as rep
from mcia.data.skeleton import (
    FOOT_JOINTS,
    FPS,
    LEFT_ANKLE,
    LEFT_HIP,
    LEFT_SHOULDER,
    NUM_JOINTS,
    PELVIS,
    RIGHT_ANKLE,
    RIGHT_HIP,
    RIGHT_SHOULDER,
)

NECK, HEAD = 12, 15
LEFT_KNEE, RIGHT_KNEE = 4, 5
LEFT_ELBOW, RIGHT_ELBOW = 18, 19
LEFT_WRIST, RIGHT_WRIST = 20, 21
HAND_RAISED_M = 0.0  # wrist above the neck
FOOT_RAISED_M = 0.12  # ankle above the floor by more than the contact threshold (SPEC §2.2)
PFC_SCALE = 1e4  # EDGE reports the mean times 10^4

GEOMETRIC_NAMES: tuple[str, ...] = (
    "l_hand_forward", "r_hand_forward", "l_hand_above_neck", "r_hand_above_neck",
    "l_hand_sideways", "r_hand_sideways", "l_wrist_over_pelvis", "r_wrist_over_pelvis",
    "l_elbow_cos", "r_elbow_cos", "l_knee_cos", "r_knee_cos", "l_foot_in_front",
    "l_foot_raised", "r_foot_raised", "feet_apart", "hands_apart", "torso_lean_cos",
    "head_forward", "pelvis_height",
)
INTERACTION_NAMES: tuple[str, ...] = (
    "hip_distance", "facing_cos", "faces_other_min", "faces_other_max",
    "wrists_same_side_l", "wrists_same_side_r", "wrists_cross_min", "wrists_cross_max",
)
KINETIC_DIM = 3 * NUM_JOINTS
GEOMETRIC_DIM = len(GEOMETRIC_NAMES)
INTERACTION_DIM = 2 * len(INTERACTION_NAMES)


def _check_motion(positions, name: str, min_frames: int) -> jax.Array:
    positions = jnp.asarray(positions)
    if positions.ndim < 3 or positions.shape[-2:] != (NUM_JOINTS, 3) or positions.shape[-3] < min_frames:
        raise ValueError(f"{name}: positions must be [..., frames >= {min_frames}, {NUM_JOINTS}, 3], "
                         f"got {positions.shape}")
    return positions


def _norm(x: jax.Array) -> jax.Array:
    return jnp.sqrt(jnp.sum(jnp.square(x), axis=-1) + 1e-12)


def _cos(a: jax.Array, b: jax.Array) -> jax.Array:
    return jnp.sum(a * b, axis=-1) / (_norm(a) * _norm(b))


# ----------------------------------------------------------------------------- features


def kinetic_features(positions: jax.Array, fps: float = FPS) -> jax.Array:
    """``[..., F >= 3, 22, 3]`` -> ``[..., 66]``: per joint (joint-major) mean horizontal kinetic
    energy, mean vertical kinetic energy (J/kg), mean acceleration magnitude (m/s²)."""
    positions = _check_motion(positions, "kinetic_features", 3)
    v = (positions[..., 1:, :, :] - positions[..., :-1, :, :]) * fps  # [..., F-1, 22, 3]
    a = (v[..., 1:, :, :] - v[..., :-1, :, :]) * fps  # [..., F-2, 22, 3]
    ke_h = jnp.mean(0.5 * (v[..., 0] ** 2 + v[..., 2] ** 2), axis=-2)  # [..., 22]
    ke_v = jnp.mean(0.5 * v[..., 1] ** 2, axis=-2)
    acc = jnp.mean(_norm(a), axis=-2)
    return jnp.stack([ke_h, ke_v, acc], axis=-1).reshape(*positions.shape[:-3], KINETIC_DIM)


def _body_frame(positions: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``[..., 22, 3]`` -> (forward ``[..., 3]``, right ``[..., 3]``) unit horizontal axes."""
    forward = rep.facing_direction(positions)
    right = jnp.stack([-forward[..., 2], jnp.zeros_like(forward[..., 0]), forward[..., 0]], axis=-1)
    return forward, right


def geometric_frame_relations(positions: jax.Array) -> jax.Array:
    """Per-frame pose relations ``[..., 22, 3]`` -> ``[..., 20]`` (order of ``GEOMETRIC_NAMES``;
    booleans as 0/1, lengths in metres)."""
    p = positions
    forward, right = _body_frame(p)
    pelvis = p[..., PELVIS, :]
    wrists = p[..., (LEFT_WRIST, RIGHT_WRIST), :]  # [..., 2, 3]
    rel = wrists - pelvis[..., None, :]
    hand_forward = jnp.sum(rel * forward[..., None, :], axis=-1)  # [..., 2]
    hand_side = jnp.abs(jnp.sum(rel * right[..., None, :], axis=-1))
    hand_up = (wrists[..., 1] - p[..., NECK, 1][..., None] > HAND_RAISED_M).astype(p.dtype)
    wrist_over_pelvis = rel[..., 1]

    def bend(a, b, c):  # cosine of the angle at b (1 = folded, -1 = straight)
        return _cos(p[..., a, :] - p[..., b, :], p[..., c, :] - p[..., b, :])

    elbows = jnp.stack([bend(LEFT_SHOULDER, LEFT_ELBOW, LEFT_WRIST), bend(RIGHT_SHOULDER, RIGHT_ELBOW, RIGHT_WRIST)], -1)
    knees = jnp.stack([bend(LEFT_HIP, LEFT_KNEE, LEFT_ANKLE), bend(RIGHT_HIP, RIGHT_KNEE, RIGHT_ANKLE)], -1)
    ankles = p[..., (LEFT_ANKLE, RIGHT_ANKLE), :]
    l_in_front = (jnp.sum((ankles[..., 0, :] - ankles[..., 1, :]) * forward, axis=-1) > 0).astype(p.dtype)
    foot_raised = (ankles[..., 1] > FOOT_RAISED_M).astype(p.dtype)  # [..., 2]
    feet_apart = _norm((ankles[..., 0, :] - ankles[..., 1, :])[..., jnp.array([0, 2])])
    hands_apart = _norm(wrists[..., 0, :] - wrists[..., 1, :])
    up = jnp.zeros_like(pelvis).at[..., 1].set(1.0)
    lean = _cos(p[..., NECK, :] - pelvis, up)
    head_forward = jnp.sum((p[..., HEAD, :] - p[..., NECK, :]) * forward, axis=-1)
    scalars = jnp.stack([l_in_front, feet_apart, hands_apart, lean, head_forward, pelvis[..., 1]], axis=-1)
    pairs = jnp.stack([hand_forward, hand_up, hand_side, wrist_over_pelvis, elbows, knees], axis=-2)  # [..., 6, 2]
    flat = pairs.reshape(*pairs.shape[:-2], 12)
    return jnp.concatenate([flat, scalars[..., :1], foot_raised, scalars[..., 1:]], axis=-1)


def geometric_features(positions: jax.Array) -> jax.Array:
    """``[..., F, 22, 3]`` -> ``[..., 20]``: :func:`geometric_frame_relations` averaged over frames."""
    positions = _check_motion(positions, "geometric_features", 1)
    return jnp.mean(geometric_frame_relations(positions), axis=-2)


def interaction_frame_relations(pair: jax.Array) -> jax.Array:
    """``[..., 2, F, 22, 3]`` -> ``[..., F, 8]`` partner relations (order of ``INTERACTION_NAMES``)."""
    a, b = pair[..., 0, :, :, :], pair[..., 1, :, :, :]
    ground = jnp.array([0, 2])
    hips = (b[..., PELVIS, :] - a[..., PELVIS, :])[..., ground]  # [..., F, 2] a -> b
    dist = _norm(hips)
    fa, fb = rep.facing_direction(a)[..., ground], rep.facing_direction(b)[..., ground]
    facing = _cos(fa, fb)
    toward_a, toward_b = _cos(fa, hips), _cos(fb, -hips)
    wa, wb = a[..., (LEFT_WRIST, RIGHT_WRIST), :], b[..., (LEFT_WRIST, RIGHT_WRIST), :]
    same_l, same_r = _norm(wa[..., 0, :] - wb[..., 0, :]), _norm(wa[..., 1, :] - wb[..., 1, :])
    cross_1, cross_2 = _norm(wa[..., 0, :] - wb[..., 1, :]), _norm(wa[..., 1, :] - wb[..., 0, :])
    return jnp.stack([dist, facing, jnp.minimum(toward_a, toward_b), jnp.maximum(toward_a, toward_b),
                      same_l, same_r, jnp.minimum(cross_1, cross_2), jnp.maximum(cross_1, cross_2)], axis=-1)


def interaction_features(pair: jax.Array) -> jax.Array:
    """``[..., 2, F, 22, 3]`` -> ``[..., 16]``: mean then standard deviation over frames of
    :func:`interaction_frame_relations`."""
    pair = _check_motion(pair, "interaction_features", 1)
    if pair.ndim < 4 or pair.shape[-4] != 2:
        raise ValueError(f"interaction_features: pair must be [..., 2, frames, {NUM_JOINTS}, 3], got {pair.shape}")
    rel = interaction_frame_relations(pair)
    return jnp.concatenate([jnp.mean(rel, axis=-2), jnp.std(rel, axis=-2)], axis=-1)


def physical_foot_contact(positions: jax.Array) -> jax.Array:
    """EDGE's PFC of each window: ``[..., F >= 3, 22, 3]`` -> ``[...]`` (times ``PFC_SCALE``)."""
    positions = _check_motion(positions, "physical_foot_contact", 3)
    root = positions[..., PELVIS, :]
    v = (root[..., 1:, :] - root[..., :-1, :]) * FPS
    acc = (v[..., 1:, :] - v[..., :-1, :]) * FPS  # [..., F-2, 3]
    acc = acc.at[..., 1].set(jnp.maximum(acc[..., 1], 0.0))
    acc = _norm(acc)
    acc = acc / jnp.maximum(jnp.max(acc, axis=-1, keepdims=True), 1e-9)
    feet = positions[..., FOOT_JOINTS, :][..., jnp.array([0, 2])]  # [..., F, 4, 2] l ankle, l toe, r ankle, r toe
    step = feet[..., 2:, :, :] - feet[..., 1:-1, :, :]
    speed = jnp.sqrt(jnp.sum(step * step, axis=-1))  # [..., F-2, 4] m/frame, aligned with acc; exact 0 when planted
    left = jnp.minimum(speed[..., 0], speed[..., 1])
    right = jnp.minimum(speed[..., 2], speed[..., 3])
    return PFC_SCALE * jnp.mean(left * right * acc, axis=-1)


# ----------------------------------------------------------------------------- statistics


class Moments(NamedTuple):
    """Pooled sums of a feature set (add them across batches, then :func:`stats_from_moments`)."""

    count: jax.Array  # [] sum of weights
    total: jax.Array  # [D] weighted sum of features
    outer: jax.Array  # [D, D] weighted sum of outer products


class GaussianStats(NamedTuple):
    mean: jax.Array  # [D]
    cov: jax.Array  # [D, D]
    std: jax.Array  # [D] sqrt of the diagonal


def moment_sums(features: jax.Array, weights: jax.Array | None = None) -> Moments:
    """``[M, D]`` features (``weights [M]``: 1 to count a row, 0 to leave it out) -> :class:`Moments`."""
    chex.assert_rank(features, 2)
    w = jnp.ones(features.shape[:1], features.dtype) if weights is None else jnp.asarray(weights, features.dtype)
    chex.assert_shape(w, features.shape[:1])
    fw = features * w[:, None]
    return Moments(jnp.sum(w), jnp.sum(fw, axis=0), fw.T @ features)


def stats_from_moments(m: Moments) -> GaussianStats:
    """Mean and (population) covariance from pooled sums; a leading batch axis is summed first."""
    m = Moments(*(np.asarray(x, np.float64) for x in m))
    if m.total.ndim == 2:  # per-seed sums [K, D]
        m = Moments(m.count.sum(), m.total.sum(axis=0), m.outer.sum(axis=0))
    if m.count < 2:
        raise ValueError(f"stats_from_moments: need >= 2 samples, got {m.count:g}")
    mean = m.total / m.count
    cov = m.outer / m.count - np.outer(mean, mean)
    cov = 0.5 * (cov + cov.T)
    return GaussianStats(mean, cov, np.sqrt(np.maximum(np.diag(cov), 0.0)))


def gaussian_stats(features) -> GaussianStats:
    """``[M, D]`` -> :class:`GaussianStats` (float64, on host)."""
    features = np.asarray(features, np.float64)
    if features.ndim != 2 or len(features) < 2:
        raise ValueError(f"gaussian_stats: features must be [M >= 2, D], got {features.shape}")
    return stats_from_moments(Moments(np.float64(len(features)), features.sum(0), features.T @ features))


def normalised_stats(stats: GaussianStats, reference: GaussianStats, min_std: float = 1e-6) -> GaussianStats:
    """``stats`` of features after ``(x - reference.mean) / reference.std`` (Bailando's normalisation)."""
    s = np.maximum(np.asarray(reference.std, np.float64), min_std)
    mean = (np.asarray(stats.mean) - np.asarray(reference.mean)) / s
    cov = np.asarray(stats.cov) / np.outer(s, s)
    return GaussianStats(mean, cov, np.sqrt(np.maximum(np.diag(cov), 0.0)))


def _sqrt_psd(c):
    """Symmetric square root of a PSD matrix by eigendecomposition (eigenvalues clipped at 0)."""
    w, v = jnp.linalg.eigh(0.5 * (c + c.T))
    return (v * jnp.sqrt(jnp.maximum(w, 0.0))[None, :]) @ v.T


def frechet_distance(mean_a, cov_a, mean_b, cov_b) -> jax.Array:
    """Fréchet distance of two Gaussians: ``|mu_a - mu_b|^2 + tr(C_a + C_b - 2 (C_a C_b)^{1/2})``.

    ``tr (C_a C_b)^{1/2}`` is the sum of the square roots of the eigenvalues of the symmetric PSD
    ``C_a^{1/2} C_b C_a^{1/2}`` (same spectrum), so no general matrix square root is needed.
    Inputs ``[D]``, ``[D, D]``; jit-able; float64 inputs on host stay float64 under numpy x64.
    """
    mean_a, mean_b = jnp.asarray(mean_a), jnp.asarray(mean_b)
    cov_a, cov_b = jnp.asarray(cov_a), jnp.asarray(cov_b)
    d = mean_a.shape[-1]
    chex.assert_shape([mean_a, mean_b], (d,))
    chex.assert_shape([cov_a, cov_b], (d, d))
    root_a = _sqrt_psd(cov_a)
    middle = root_a @ cov_b @ root_a
    eig = jnp.linalg.eigvalsh(0.5 * (middle + middle.T))
    trace_sqrt = jnp.sum(jnp.sqrt(jnp.maximum(eig, 0.0)))
    value = jnp.sum((mean_a - mean_b) ** 2) + jnp.trace(cov_a) + jnp.trace(cov_b) - 2.0 * trace_sqrt
    return jnp.maximum(value, 0.0)


def fid(stats: GaussianStats, reference: GaussianStats) -> float:
    """FID of ``stats`` against ``reference``, both normalised by the reference (Bailando)."""
    a, b = normalised_stats(stats, reference), normalised_stats(reference, reference)
    return float(frechet_distance(a.mean, a.cov, b.mean, b.cov))


FEATURE_SETS = ("kinetic", "geometric", "interaction")


def pair_window_features(pair: jax.Array) -> dict[str, jax.Array]:
    """Every feature set of pair windows ``[M, 2, F, 22, 3]``: kinetic and geometric per person
    ``[2 M, D]`` (person-major within a window: rows ``2 m, 2 m + 1``), interaction ``[M, 16]``."""
    chex.assert_rank(pair, 5)
    people = pair.reshape(-1, *pair.shape[2:])
    return {"kinetic": kinetic_features(people), "geometric": geometric_features(people),
            "interaction": interaction_features(pair)}


def reference_stats(pair) -> dict[str, GaussianStats]:
    """Reference statistics of real pair windows ``[M, 2, F, 22, 3]`` (on host)."""
    feats = jax.jit(pair_window_features)(jnp.asarray(pair))
    return {k: gaussian_stats(v) for k, v in feats.items()}


def split_half_fid(pair, seed: int = 0) -> dict[str, float]:
    """The FID floor: FID between two random halves of real pair windows ``[M, 2, F, 22, 3]``,
    each against the Gaussian of the other normalised by the whole set."""
    pair = np.asarray(pair)
    order = np.random.default_rng(seed).permutation(len(pair))
    half = len(pair) // 2
    if half < 2:
        raise ValueError(f"split_half_fid: need >= 4 windows, got {len(pair)}")
    whole = reference_stats(pair)
    a, b = reference_stats(pair[order[:half]]), reference_stats(pair[order[half:2 * half]])
    out = {}
    for k in FEATURE_SETS:
        na, nb = normalised_stats(a[k], whole[k]), normalised_stats(b[k], whole[k])
        out[k] = float(frechet_distance(na.mean, na.cov, nb.mean, nb.cov))
    return out


__all__ = [
    "FEATURE_SETS", "GEOMETRIC_NAMES", "GaussianStats", "INTERACTION_NAMES", "Moments", "fid",
    "frechet_distance", "gaussian_stats", "geometric_features", "interaction_features",
    "kinetic_features", "moment_sums", "normalised_stats", "pair_window_features",
    "physical_foot_contact", "reference_stats", "split_half_fid", "stats_from_moments",
]
