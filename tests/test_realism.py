"""Realism metrics: the Fréchet distance, kinetic / geometric / interaction features, PFC."""

from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from mcia import representation as rep
from mcia.evaluation import realism as R

DUETS = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "cmu_duets"
VARIANTS = [pytest.param(lambda f: f, id="eager"), pytest.param(jax.jit, id="jit")]


def _features(seed=0, m=400, d=6):
    rng = np.random.default_rng(seed)
    mix = rng.normal(size=(d, d))
    return rng.normal(size=(m, d)) @ mix + rng.normal(size=d)


def test_fid_of_a_set_against_itself_is_zero_and_grows_with_a_known_shift():
    x = _features()
    ref = R.gaussian_stats(x)
    assert abs(R.fid(ref, ref)) < 1e-4
    d = x.shape[1]
    previous = 0.0
    for delta in (0.25, 0.5, 1.0, 2.0):
        shifted = R.gaussian_stats(x + delta * ref.std)  # every feature moved by delta of its std
        value = R.fid(shifted, ref)
        np.testing.assert_allclose(value, d * delta**2, rtol=1e-3)  # normalised: only the mean term
        assert value > previous
        previous = value
    # A spread scaled by s: tr(C + s^2 C - 2 s C) = (1 - s)^2 tr(C) in normalised units.
    scaled = R.gaussian_stats(ref.mean + 1.5 * (x - ref.mean))
    corr_trace = np.trace(R.normalised_stats(ref, ref).cov)
    np.testing.assert_allclose(R.fid(scaled, ref), 0.25 * corr_trace, rtol=1e-3)


@pytest.mark.parametrize("variant", VARIANTS)
def test_frechet_distance_matches_a_general_matrix_square_root(variant):
    a, b = R.gaussian_stats(_features(1)), R.gaussian_stats(_features(2) * 0.7)
    want = (np.sum((a.mean - b.mean) ** 2) + np.trace(a.cov) + np.trace(b.cov)
            - 2 * np.real(np.trace(scipy.linalg.sqrtm(a.cov @ b.cov))))
    got = float(variant(R.frechet_distance)(*(jnp.asarray(v, jnp.float32) for v in (a.mean, a.cov, b.mean, b.cov))))
    np.testing.assert_allclose(got, want, rtol=1e-4)


def test_pooled_moments_equal_the_direct_statistics():
    x = _features(3, m=60)
    w = (np.arange(60) % 3 != 0).astype(np.float32)
    m = jax.jit(R.moment_sums)(jnp.asarray(x, jnp.float32), jnp.asarray(w))
    per_seed = R.Moments(*(jnp.stack([v / 2, v / 2]) for v in m))  # two "seeds" of half the sums
    got, want = R.stats_from_moments(per_seed), R.gaussian_stats(x[w > 0])
    np.testing.assert_allclose(got.mean, want.mean, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(got.cov, want.cov, rtol=1e-3, atol=1e-3)


def _body(seed=0) -> np.ndarray:
    """A standing body ``[22, 3]``: random limbs around a pelvis at 0.9 m, feet on the floor."""
    rng = np.random.default_rng(seed)
    body = rng.normal(scale=0.15, size=(22, 3))
    body[:, 1] += 1.0
    body[0] = [0.0, 0.9, 0.0]
    body[[1, 2, 16, 17], 0] = [0.1, -0.1, 0.2, -0.2]  # hips and shoulders across x: faces -z or +z
    body[[7, 8, 10, 11], 1] = [0.08, 0.08, 0.02, 0.02]
    return body.astype(np.float32)


def _moving(frames=12, velocity=(0.0, 0.0, 0.0), yaw=0.0, offset=(0.0, 0.0, 0.0), seed=0) -> np.ndarray:
    body = rep.rotate_y(jnp.asarray(_body(seed)), jnp.float32(yaw))
    t = np.arange(frames, dtype=np.float32)[:, None, None]
    return np.asarray(body)[None] + t * np.asarray(velocity, np.float32) + np.asarray(offset, np.float32)


@pytest.mark.parametrize("variant", VARIANTS)
def test_kinetic_features_of_known_motion(variant):
    feats = variant(R.kinetic_features)
    np.testing.assert_allclose(np.asarray(feats(jnp.asarray(_moving()))), 0.0, atol=1e-5)  # standing still
    f = np.asarray(feats(jnp.asarray(_moving(velocity=(0.01, 0.02, 0.0))))).reshape(22, 3)
    np.testing.assert_allclose(f[:, 0], 0.5 * (0.01 * 30) ** 2, rtol=1e-3)  # horizontal KE, m/s
    np.testing.assert_allclose(f[:, 1], 0.5 * (0.02 * 30) ** 2, rtol=1e-3)  # vertical KE
    np.testing.assert_allclose(f[:, 2], 0.0, atol=1e-2)  # no acceleration


@pytest.mark.parametrize("variant", VARIANTS)
def test_geometric_and_interaction_features_ignore_placement_and_order(variant):
    a, b = _moving(seed=1), _moving(seed=2, offset=(0.0, 0.0, 0.8), yaw=np.pi)
    pair = np.stack([a, b])
    moved = np.stack([np.asarray(rep.rotate_y(jnp.asarray(p), jnp.float32(0.7))) + np.array([3.0, 0.0, -2.0], np.float32)
                      for p in pair])
    geo, inter = variant(R.geometric_features), variant(R.interaction_features)
    np.testing.assert_allclose(np.asarray(geo(jnp.asarray(moved))), np.asarray(geo(jnp.asarray(pair))), atol=1e-4)
    f = np.asarray(inter(jnp.asarray(pair)))
    np.testing.assert_allclose(np.asarray(inter(jnp.asarray(moved))), f, atol=1e-4)
    np.testing.assert_allclose(np.asarray(inter(jnp.asarray(pair[::-1]))), f, atol=1e-4)  # swap the partners
    assert abs(f[0] - 0.8) < 1e-4 and f[8] < 1e-4  # hip distance 0.8 m, constant (std 0)
    feats = jax.jit(R.pair_window_features)(jnp.asarray(np.stack([pair] * 3)))
    chex.assert_shape([feats["kinetic"], feats["geometric"], feats["interaction"]],
                      [(6, R.KINETIC_DIM), (6, R.GEOMETRIC_DIM), (3, R.INTERACTION_DIM)])


@pytest.mark.parametrize("variant", VARIANTS)
def test_pfc_is_zero_with_a_planted_foot_and_the_hand_value_when_both_slide(variant):
    pfc = variant(R.physical_foot_contact)
    frames = 10
    accel = 0.5 * 2.0 * (np.arange(frames) / 30.0) ** 2  # x(t) = a t^2 / 2, a = 2 m/s^2
    sliding = _moving(frames) + np.stack([accel, 0 * accel, 0 * accel], -1)[:, None, :].astype(np.float32)
    speed = accel[2:] - accel[1:-1]  # each foot joint's step, m/frame; root acceleration normalised to 1
    np.testing.assert_allclose(float(pfc(jnp.asarray(sliding))), 1e4 * np.mean(speed**2), rtol=1e-3)
    planted = sliding.copy()
    planted[:, 10] = sliding[0, 10]  # the left toe stays where it is
    assert abs(float(pfc(jnp.asarray(planted)))) < 1e-6
    assert float(pfc(jnp.asarray(_moving(frames)))) == 0.0  # standing still


@pytest.mark.skipif(not DUETS.is_dir(), reason="../shared/data/cmu_duets not present")
def test_real_windows_floor_below_a_faster_copy():
    from mcia.data import cmu

    pos = cmu.load_pair(DUETS / "60_12_scaled.bvh", DUETS / "61_12_scaled.bvh").positions
    windows = np.stack([pos[:, i:i + 20] for i in range(0, 800, 7)])  # [115, 2, 20, 22, 3]
    floor = R.split_half_fid(windows)
    assert all(np.isfinite(v) and v >= 0 for v in floor.values()), floor
    ref = R.reference_stats(windows)
    fast = np.stack([pos[:, i:i + 40:2] for i in range(0, 800, 7)])  # the same dance at double speed
    fast_stats = R.reference_stats(fast)
    assert R.fid(fast_stats["kinetic"], ref["kinetic"]) > 3 * floor["kinetic"]
    pfc = np.asarray(jax.jit(R.physical_foot_contact)(jnp.asarray(windows.reshape(-1, 20, 22, 3))))
    assert np.isfinite(pfc).all() and 0 < pfc.mean() < 10  # real feet mostly support the body


def test_bad_shapes_are_clear_errors():
    with pytest.raises(ValueError, match="kinetic_features.*frames >= 3"):
        R.kinetic_features(jnp.zeros((2, 22, 3)))
    with pytest.raises(ValueError, match="interaction_features.*\\[..., 2, frames"):
        R.interaction_features(jnp.zeros((3, 5, 22, 3)))
    with pytest.raises(ValueError, match="gaussian_stats"):
        R.gaussian_stats(np.zeros((1, 4)))
