"""Per-person representation: InterGen's 262 numbers a frame (docs/METHOD.md, Representation).

Everything here is pure ``jax.numpy`` and works under ``jit``, ``vmap`` and ``grad``:
canonicalisation runs inside the differentiable guidance function, mirror and swap inside
the jitted training step.

Layout of one person's frame (``FEATURE_DIM = 262``):

| slice        | content                                                            |
|--------------|--------------------------------------------------------------------|
| ``POSITIONS``  0:66    | 22 joint positions (canonical frame), flattened ``[22, 3]`` |
| ``VELOCITIES`` 66:132  | ``pos[f+1] - pos[f]`` (per frame), flattened ``[22, 3]``    |
| ``ROTATIONS``  132:258 | 6D local rotations of joints 1..21, ``[21, 6]``             |
| ``CONTACTS``   258:262 | foot contacts at ``FOOT_JOINTS`` (l ankle, l toe, r ankle, r toe) |

Conventions:

- World and canonical frames are y-up, metres, floor at y = 0.
- **Yaw** is the heading measured about +Y from +Z towards +X: a body with yaw ``a`` faces
  ``(sin a, 0, cos a)``; ``rotate_y(p, a)`` is the right-handed rotation ``R_y(a)`` about +Y,
  which takes +Z to that heading. ``to_canonical(p, frame) = R_y(-frame.yaw) (p - origin)``,
  so a body whose facing has yaw ``frame.yaw`` faces +Z afterwards.
- ``CanonicalFrame.origin`` always has y = 0: the transform is a rigid motion of the ground
  plane, so heights (and the foot contacts that depend on them) are untouched.
- 6D rotation = first two columns of the matrix, ``concat(R[:, 0], R[:, 1])``.
"""

from __future__ import annotations

from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mcia.data.skeleton import (
    FOOT_HEIGHT_THRESHOLDS,
    FOOT_JOINTS,
    FOOT_VELOCITY_THRESHOLD,
    LEFT_HIP,
    LEFT_SHOULDER,
    MIRROR_PERMUTATION,
    NUM_JOINTS,
    PELVIS,
    RIGHT_HIP,
    RIGHT_SHOULDER,
    SMPL_PARENTS,
)

FEATURE_DIM = 262
POSITIONS = slice(0, 66)
VELOCITIES = slice(66, 132)
ROTATIONS = slice(132, 258)
CONTACTS = slice(258, 262)

# Floor for per-feature std in ``compute_norm_stats``. Real signals in this representation are
# all well above it (the slowest, a pelvis's vertical per-frame velocity, is a few mm/frame),
# while features that are constant in the data (6D of end-site or unanimated joints, a contact
# that never fires) have std ~0 and would turn float round-off into huge normalised values.
DEFAULT_MIN_STD = 1e-3

_EPS = 1e-8
_UP = np.array([0.0, 1.0, 0.0], np.float32)


# --------------------------------------------------------------------------- rotations


def rotation_6d(rotations: jax.Array) -> jax.Array:
    """``[..., 3, 3]`` rotation matrices -> ``[..., 6]``: their first two columns, concatenated."""
    _check_trailing(rotations, (3, 3), "rotation_6d: rotations")
    return jnp.concatenate([rotations[..., :, 0], rotations[..., :, 1]], axis=-1)


def rotation_6d_to_matrix(d6: jax.Array) -> jax.Array:
    """``[..., 6]`` -> ``[..., 3, 3]`` by Gram-Schmidt; the third column is the cross product."""
    _check_trailing(d6, (6,), "rotation_6d_to_matrix: d6")
    b1 = _normalize(d6[..., 0:3])
    a2 = d6[..., 3:6]
    b2 = _normalize(a2 - jnp.sum(b1 * a2, axis=-1, keepdims=True) * b1)
    b3 = jnp.cross(b1, b2)
    return jnp.stack([b1, b2, b3], axis=-1)


def rotation_y(yaw: jax.Array) -> jax.Array:
    """``[...]`` angles (radians) -> ``[..., 3, 3]`` right-handed rotations about +Y."""
    yaw = jnp.asarray(yaw)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    zero, one = jnp.zeros_like(yaw), jnp.ones_like(yaw)
    rows = [
        jnp.stack([c, zero, s], axis=-1),
        jnp.stack([zero, one, zero], axis=-1),
        jnp.stack([-s, zero, c], axis=-1),
    ]
    return jnp.stack(rows, axis=-2)


def rotate_y(points: jax.Array, yaw: jax.Array) -> jax.Array:
    """Rotate ``points [..., 3]`` about +Y by ``yaw``: +Z goes to ``(sin yaw, 0, cos yaw)``.

    ``yaw`` has the leading dims of ``points`` (or fewer, matched from the left; a scalar
    rotates everything by the same angle).
    """
    _check_trailing(points, (3,), "rotate_y: points")
    yaw = _expand_like(jnp.asarray(yaw), points.ndim - 1)
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    return jnp.stack([c * x + s * z, y, -s * x + c * z], axis=-1)


def bone_lengths(positions: jax.Array) -> jax.Array:
    """``[..., 22, 3] -> [..., 21]`` metres; bone ``b`` joins joint ``b + 1`` to its SMPL parent."""
    _check_trailing(jnp.asarray(positions), (NUM_JOINTS, 3), "bone_lengths: positions")
    child = np.arange(1, NUM_JOINTS)
    return jnp.linalg.norm(positions[..., child, :] - positions[..., SMPL_PARENTS[child], :], axis=-1)


# --------------------------------------------------------------------------- canonical frame


class CanonicalFrame(NamedTuple):
    """A rigid transform of the ground plane: heading ``yaw [...]`` (radians) and
    ``origin [..., 3]`` (y = 0). ``to_canonical`` maps world -> canonical."""

    yaw: jax.Array
    origin: jax.Array


def facing_direction(positions: jax.Array) -> jax.Array:
    """``[..., 22, 3]`` -> ``[..., 3]`` unit horizontal forward vector from hips and shoulders.

    ``across = (right_hip - left_hip) + (right_shoulder - left_shoulder)`` and
    ``forward = normalise(cross(up, across))`` (y is zero by construction). A body with its
    left side at +X faces +Z.
    """
    _check_trailing(positions, (NUM_JOINTS, 3), "facing_direction: positions")
    across = (positions[..., RIGHT_HIP, :] - positions[..., LEFT_HIP, :]) + (
        positions[..., RIGHT_SHOULDER, :] - positions[..., LEFT_SHOULDER, :]
    )
    # cross((0, 1, 0), a) = (a_z, 0, -a_x)
    forward = jnp.stack(
        [across[..., 2], jnp.zeros_like(across[..., 0]), -across[..., 0]], axis=-1
    )
    return _normalize(forward)


def facing_yaw(positions: jax.Array) -> jax.Array:
    """``[..., 22, 3]`` -> ``[...]`` yaw of ``facing_direction`` (0 when facing +Z)."""
    forward = facing_direction(positions)
    return jnp.arctan2(forward[..., 0], forward[..., 2])


def canonical_frame(positions: jax.Array) -> CanonicalFrame:
    """Frame of a two-person window ``[2, frames, 22, 3]``: person A's pelvis (x, z) and
    facing at frame 0. Leading batch dims ``[..., 2, frames, 22, 3]`` give ``yaw [...]``."""
    _check_trailing(positions, (NUM_JOINTS, 3), "canonical_frame: positions")
    if positions.ndim < 4 or positions.shape[-4] != 2:
        raise ValueError(
            f"canonical_frame: positions must be [..., 2, frames, 22, 3], got {positions.shape}"
        )
    first = positions[..., 0, 0, :, :]  # person A, frame 0: [..., 22, 3]
    pelvis = first[..., PELVIS, :]
    origin = pelvis * jnp.array([1.0, 0.0, 1.0], dtype=pelvis.dtype)
    return CanonicalFrame(yaw=facing_yaw(first), origin=origin)


def identity_frame(dtype=jnp.float32) -> CanonicalFrame:
    """The frame whose ``to_canonical`` is the identity."""
    return CanonicalFrame(yaw=jnp.zeros((), dtype), origin=jnp.zeros((3,), dtype))


def to_canonical(points: jax.Array, frame: CanonicalFrame) -> jax.Array:
    """World ``points [..., 3]`` -> canonical: ``R_y(-yaw) (p - origin)``, origin's y taken as 0.

    The frame's leading dims are the leading dims of ``points`` (a scalar-yaw frame applies
    to every point).
    """
    _check_trailing(points, (3,), "to_canonical: points")
    origin = _ground(_expand_like(frame.origin, points.ndim - 1, trailing=1))
    return rotate_y(points - origin, -jnp.asarray(frame.yaw))


def to_world(points: jax.Array, frame: CanonicalFrame) -> jax.Array:
    """Canonical ``points [..., 3]`` -> world; the exact inverse of ``to_canonical``."""
    _check_trailing(points, (3,), "to_world: points")
    origin = _ground(_expand_like(frame.origin, points.ndim - 1, trailing=1))
    return rotate_y(points, frame.yaw) + origin


def canonicalize(
    positions: jax.Array, rotations: jax.Array | None = None
) -> tuple[jax.Array, jax.Array | None, CanonicalFrame]:
    """Put a two-person window in its canonical frame (A's pelvis at the xz origin, facing +Z,
    at frame 0).

    Args:
      positions: ``[2, frames, 22, 3]`` world positions (y-up, floor at 0).
      rotations: ``[2, frames, 22, 3, 3]`` or None; joint 0 is the pelvis's world rotation
        (it is rotated too), joints 1..21 are local and unchanged.
    Returns:
      ``(positions, rotations, frame)`` in A's frame; B is expressed in A's frame.
    """
    positions = jnp.asarray(positions)
    chex.assert_rank(positions, 4)
    frame = canonical_frame(positions)
    positions = to_canonical(positions, frame)
    if rotations is not None:
        rotations = jnp.asarray(rotations)
        chex.assert_shape(rotations, positions.shape[:-1] + (3, 3))
        root = jnp.einsum("ij,...jk->...ik", rotation_y(-frame.yaw), rotations[..., PELVIS, :, :])
        rotations = rotations.at[..., PELVIS, :, :].set(root)
    return positions, rotations, frame


# --------------------------------------------------------------------------- features


def foot_contacts(positions: jax.Array) -> jax.Array:
    """``[..., frames + 1, 22, 3]`` -> ``[..., frames, 4]`` float 0/1 contacts at ``FOOT_JOINTS``.

    1 when the squared displacement ``|pos[f+1] - pos[f]|^2 < FOOT_VELOCITY_THRESHOLD`` and the
    height at frame ``f`` is below ``FOOT_HEIGHT_THRESHOLDS``.
    """
    _check_trailing(positions, (NUM_JOINTS, 3), "foot_contacts: positions")
    if positions.ndim < 3 or positions.shape[-3] < 2:
        raise ValueError(f"foot_contacts: need [..., frames + 1 >= 2, 22, 3], got {positions.shape}")
    feet = positions[..., FOOT_JOINTS, :]  # [..., F+1, 4, 3]
    step = jnp.sum(jnp.square(feet[..., 1:, :, :] - feet[..., :-1, :, :]), axis=-1)
    height = feet[..., :-1, :, 1]
    still = step < FOOT_VELOCITY_THRESHOLD
    low = height < jnp.asarray(FOOT_HEIGHT_THRESHOLDS, dtype=positions.dtype)
    return jnp.logical_and(still, low).astype(positions.dtype)


def motion_to_features(positions: jax.Array, rotations: jax.Array | None) -> jax.Array:
    """``[..., frames + 1, 22, 3]`` positions and ``[..., frames + 1, 22, 3, 3]`` rotations ->
    ``[..., frames, 262]`` (typically ``[2, F+1, ...] -> [2, F, 262]``).

    No canonicalisation inside: the caller canonicalises first (see ``window_features``).
    ``rotations=None`` (a source without rotations, e.g. Kinect) fills the rotation slice with
    the identity; the caller masks it out of the loss.
    """
    _check_trailing(positions, (NUM_JOINTS, 3), "motion_to_features: positions")
    if positions.ndim < 3 or positions.shape[-3] < 2:
        raise ValueError(
            f"motion_to_features: need [..., frames + 1 >= 2, 22, 3], got {positions.shape}"
        )
    lead = positions.shape[:-3]
    frames = positions.shape[-3] - 1
    current = positions[..., :-1, :, :]
    velocity = positions[..., 1:, :, :] - current
    if rotations is None:
        rot6 = jnp.broadcast_to(
            jnp.array([1.0, 0.0, 0.0, 0.0, 1.0, 0.0], positions.dtype),
            lead + (frames, NUM_JOINTS - 1, 6),
        )
    else:
        chex.assert_shape(rotations, positions.shape[:-1] + (3, 3))
        rot6 = rotation_6d(rotations[..., :-1, 1:, :, :])
    features = jnp.concatenate(
        [
            current.reshape(lead + (frames, NUM_JOINTS * 3)),
            velocity.reshape(lead + (frames, NUM_JOINTS * 3)),
            rot6.reshape(lead + (frames, (NUM_JOINTS - 1) * 6)).astype(positions.dtype),
            foot_contacts(positions),
        ],
        axis=-1,
    )
    chex.assert_shape(features, lead + (frames, FEATURE_DIM))
    return features


def features_to_positions(features: jax.Array) -> jax.Array:
    """``[..., frames, 262]`` -> ``[..., frames, 22, 3]`` joint positions (slice 0:66)."""
    _check_trailing(features, (FEATURE_DIM,), "features_to_positions: features")
    return features[..., POSITIONS].reshape(features.shape[:-1] + (NUM_JOINTS, 3))


def features_to_velocities(features: jax.Array) -> jax.Array:
    """``[..., frames, 262]`` -> ``[..., frames, 22, 3]`` per-frame velocities (slice 66:132)."""
    _check_trailing(features, (FEATURE_DIM,), "features_to_velocities: features")
    return features[..., VELOCITIES].reshape(features.shape[:-1] + (NUM_JOINTS, 3))


def features_to_rotations(features: jax.Array) -> jax.Array:
    """``[..., frames, 262]`` -> ``[..., frames, 21, 3, 3]`` local rotations of joints 1..21."""
    _check_trailing(features, (FEATURE_DIM,), "features_to_rotations: features")
    d6 = features[..., ROTATIONS].reshape(features.shape[:-1] + (NUM_JOINTS - 1, 6))
    return rotation_6d_to_matrix(d6)


def window_features(
    positions: jax.Array, rotations: jax.Array | None
) -> tuple[jax.Array, CanonicalFrame]:
    """World window ``[2, frames + 1, 22, 3]`` (+ rotations ``[2, frames + 1, 22, 3, 3]``) ->
    ``(features [2, frames, 262], frame)``: ``canonicalize`` then ``motion_to_features``."""
    positions, rotations, frame = canonicalize(positions, rotations)
    return motion_to_features(positions, rotations), frame


# --------------------------------------------------------------------------- normalisation


class NormStats(NamedTuple):
    """Per-feature statistics of the training split: ``mean [262]``, ``std [262]``."""

    mean: jax.Array
    std: jax.Array


def compute_norm_stats(features, min_std: float = DEFAULT_MIN_STD) -> NormStats:
    """Mean and std per feature over every sample, person and frame.

    Args:
      features: ``[..., 262]``, e.g. ``[N, frames, 262]`` or ``[N, 2, frames, 262]``.
      min_std: floor on the std (see ``DEFAULT_MIN_STD`` for why 1e-3).
    Returns:
      ``NormStats`` of float32 numpy arrays ``[262]``.
    """
    x = np.asarray(features, dtype=np.float64)
    if x.ndim < 2 or x.shape[-1] != FEATURE_DIM:
        raise ValueError(f"compute_norm_stats: features must be [..., {FEATURE_DIM}], got {x.shape}")
    x = x.reshape(-1, FEATURE_DIM)
    if x.shape[0] == 0:
        raise ValueError("compute_norm_stats: no frames to compute statistics from")
    if not np.all(np.isfinite(x)):
        raise ValueError("compute_norm_stats: features contain NaN or inf")
    mean = x.mean(axis=0)
    std = np.maximum(x.std(axis=0), min_std)
    return NormStats(mean=mean.astype(np.float32), std=std.astype(np.float32))


def normalize(x: jax.Array, stats: NormStats) -> jax.Array:
    """``[..., 262]`` -> ``(x - mean) / std``."""
    _check_trailing(x, (FEATURE_DIM,), "normalize: x")
    return (x - stats.mean) / stats.std


def denormalize(x: jax.Array, stats: NormStats) -> jax.Array:
    """``[..., 262]`` -> ``x * std + mean``; the inverse of ``normalize``."""
    _check_trailing(x, (FEATURE_DIM,), "denormalize: x")
    return x * stats.std + stats.mean


# --------------------------------------------------------------------------- augmentation


def _mirror_tables() -> tuple[np.ndarray, np.ndarray]:
    """Gather index and sign so that ``mirrored = x[..., index] * sign`` (an exact involution)."""
    perm = MIRROR_PERMUTATION
    index = np.arange(FEATURE_DIM)
    sign = np.ones(FEATURE_DIM, np.float32)
    xyz = np.arange(3)
    for base in (POSITIONS.start, VELOCITIES.start):
        for j in range(NUM_JOINTS):
            index[base + 3 * j + xyz] = base + 3 * perm[j] + xyz
            sign[base + 3 * j] = -1.0  # negate x
    # M R M with M = diag(-1, 1, 1) flips R_ij by m_i m_j: column 0 -> (+, -, -),
    # column 1 -> (-, +, +).
    rot_sign = np.array([1.0, -1.0, -1.0, -1.0, 1.0, 1.0], np.float32)
    six = np.arange(6)
    for j in range(1, NUM_JOINTS):
        dst = ROTATIONS.start + 6 * (j - 1) + six
        index[dst] = ROTATIONS.start + 6 * (perm[j] - 1) + six
        sign[dst] = rot_sign
    # contacts (l ankle, l toe, r ankle, r toe) -> (r ankle, r toe, l ankle, l toe)
    index[CONTACTS] = CONTACTS.start + np.array([2, 3, 0, 1])
    return index, sign


_MIRROR_INDEX, _MIRROR_SIGN = _mirror_tables()
_M = np.diag([-1.0, 1.0, 1.0]).astype(np.float32)


def mirror_features(features: jax.Array) -> jax.Array:
    """Left/right mirror of ``[..., 2, frames, 262]`` (any ``[..., 262]`` works: it is per frame).

    Negates x of positions and velocities, permutes joints with ``MIRROR_PERMUTATION``,
    mirrors local rotations as ``M R M`` (``M = diag(-1, 1, 1)``) and swaps left/right
    contacts. Mirroring twice is exactly the identity; a canonical window stays canonical
    (A's pelvis stays at x = 0 and a +Z facing stays +Z).
    """
    _check_trailing(features, (FEATURE_DIM,), "mirror_features: features")
    return features[..., _MIRROR_INDEX] * jnp.asarray(_MIRROR_SIGN, features.dtype)


def mirror_motion(
    positions: jax.Array, rotations: jax.Array | None = None
) -> tuple[jax.Array, jax.Array | None]:
    """Mirror a motion about the world x = 0 plane: ``positions [..., 22, 3]``,
    ``rotations [..., 22, 3, 3]`` (joint 0 world, others local; all become ``M R M``)."""
    _check_trailing(positions, (NUM_JOINTS, 3), "mirror_motion: positions")
    m = jnp.asarray(_M, positions.dtype)
    positions = positions[..., MIRROR_PERMUTATION, :] * jnp.diag(m)
    if rotations is not None:
        _check_trailing(rotations, (NUM_JOINTS, 3, 3), "mirror_motion: rotations")
        rotations = m @ rotations[..., MIRROR_PERMUTATION, :, :] @ m
    return positions, rotations


def transform_features(features: jax.Array, frame: CanonicalFrame) -> jax.Array:
    """Apply ``to_canonical(., frame)`` to a window's features ``[..., frames, 262]``.

    Positions move rigidly, velocities only rotate; local rotations of joints 1..21 and
    contacts (heights are unchanged) stay as they are. ``frame`` has the dims of ``...``
    (or is a single frame for all).
    """
    _check_trailing(features, (FEATURE_DIM,), "transform_features: features")
    lead = features.shape[:-1]
    yaw = _expand_like(jnp.asarray(frame.yaw), len(lead))
    positions = to_canonical(
        features_to_positions(features),
        CanonicalFrame(yaw=yaw, origin=_expand_like(frame.origin, len(lead), trailing=1)),
    )
    velocities = rotate_y(features_to_velocities(features), -yaw)
    return jnp.concatenate(
        [
            positions.reshape(lead + (NUM_JOINTS * 3,)),
            velocities.reshape(lead + (NUM_JOINTS * 3,)),
            features[..., ROTATIONS.start :],
        ],
        axis=-1,
    )


def inverse_frame(frame: CanonicalFrame) -> CanonicalFrame:
    """The frame whose ``to_canonical`` is ``to_world(., frame)``: yaw ``-a``, origin
    ``-R_y(-a) o``, so that ``transform_features(f, inverse_frame(frame))`` takes canonical
    features back to the world."""
    yaw = jnp.asarray(frame.yaw)
    origin = -rotate_y(_ground(jnp.asarray(frame.origin)), -yaw)
    return CanonicalFrame(yaw=-yaw, origin=origin)


def features_to_world(features: jax.Array, frame: CanonicalFrame) -> jax.Array:
    """Canonical features ``[..., frames, 262]`` -> the same in the world (inverse of
    ``transform_features(., frame)``)."""
    return transform_features(features, inverse_frame(frame))


def swap_persons(features: jax.Array) -> jax.Array:
    """``[..., 2, frames, 262]``: B becomes A, and the window is re-canonicalised to the new A
    (its pelvis at the xz origin at frame 0, facing +Z). Swapping twice gives back a
    canonical window (up to float round-off)."""
    _check_trailing(features, (FEATURE_DIM,), "swap_persons: features")
    if features.ndim < 3 or features.shape[-3] != 2:
        raise ValueError(f"swap_persons: features must be [..., 2, frames, 262], got {features.shape}")
    swapped = jnp.flip(features, axis=-3)
    frame = canonical_frame(features_to_positions(swapped))  # yaw [...], origin [..., 3]
    # Broadcast one frame per window over its persons and frames.
    frame = CanonicalFrame(yaw=frame.yaw[..., None, None], origin=frame.origin[..., None, None, :])
    return transform_features(swapped, frame)


def augment(key: jax.Array, features: jax.Array) -> jax.Array:
    """Random left/right mirror (p = 0.5) then random person swap (p = 0.5) of one window
    ``[2, frames, 262]``. Jit-able; ``vmap`` it with split keys for a batch."""
    chex.assert_shape(features, (2, None, FEATURE_DIM))
    mirror_key, swap_key = jax.random.split(key)
    features = jnp.where(jax.random.bernoulli(mirror_key), mirror_features(features), features)
    features = jnp.where(jax.random.bernoulli(swap_key), swap_persons(features), features)
    return features


# --------------------------------------------------------------------------- helpers


def _normalize(v: jax.Array) -> jax.Array:
    """Unit vectors along the last axis; the floor keeps gradients finite at zero length."""
    return v * jax.lax.rsqrt(jnp.maximum(jnp.sum(jnp.square(v), axis=-1, keepdims=True), _EPS**2))


def _ground(origin: jax.Array) -> jax.Array:
    return origin * jnp.array([1.0, 0.0, 1.0], dtype=origin.dtype)


def _expand_like(x: jax.Array, ndim: int, trailing: int = 0) -> jax.Array:
    """Append singleton axes so that ``x``'s leading dims (all but ``trailing``) line up, from
    the left, with ``ndim`` leading dims of the array it broadcasts against."""
    x = jnp.asarray(x)
    extra = ndim - (x.ndim - trailing)
    if extra < 0:
        raise ValueError(
            f"frame/angle of shape {x.shape} has more leading dims than the points ({ndim})"
        )
    if trailing:
        return x.reshape(x.shape[: x.ndim - trailing] + (1,) * extra + x.shape[x.ndim - trailing :])
    return x.reshape(x.shape + (1,) * extra)


def _check_trailing(x, shape: tuple[int, ...], what: str) -> None:
    if x.ndim < len(shape) or tuple(x.shape[x.ndim - len(shape) :]) != shape:
        dims = ", ".join(str(s) for s in shape)
        raise ValueError(f"{what} must be [..., {dims}], got {tuple(x.shape)}")
