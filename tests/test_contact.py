"""Capsule body contact: segment distances and depths of known overlaps, under jit."""

from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcia.evaluation import contact as CT

DUETS = Path(__file__).resolve().parents[1] / ".." / "shared" / "data" / "cmu_duets"
VARIANTS = [pytest.param(lambda f: f, id="eager"), pytest.param(jax.jit, id="jit")]


def _seg(*points):
    return [jnp.asarray(p, jnp.float32) for p in points]


@pytest.mark.parametrize("variant", VARIANTS)
def test_segment_distance_of_known_configurations(variant):
    dist = variant(CT.segment_distance)
    cases = [  # (p1, q1, p2, q2, distance)
        ((0, 0, 0), (0, 1, 0), (0.1, 0, 0), (0.1, 1, 0), 0.1),  # parallel, side by side
        ((0, 0, 0), (1, 0, 0), (0.5, 0.3, -1), (0.5, 0.3, 1), 0.3),  # crossing, one above the other
        ((0, 0, 0), (1, 0, 0), (0.5, 0.2, 0), (0.5, 1.0, 0), 0.2),  # T: an end above the middle
        ((0, 0, 0), (1, 0, 0), (1.5, 0, 0), (2.0, 0, 0), 0.5),  # collinear, apart
        ((0, 0, 0), (0, 0, 0), (0, 0.4, 0), (0, 0.4, 0), 0.4),  # two points
        ((0, 0, 0), (1, 0, 0), (0.3, 0.25, 0), (0.3, 0.25, 0), 0.25),  # a point over a segment
        ((0, 0, 0), (1, 0, 0), (2, 1, 0), (3, 1, 0), np.sqrt(2.0)),  # parallel, offset past the end
    ]
    for p1, q1, p2, q2, want in cases:
        np.testing.assert_allclose(float(dist(*_seg(p1, q1, p2, q2))), want, atol=1e-5)
    batch = dist(*[jnp.stack([jnp.asarray(c[i], jnp.float32) for c in cases]) for i in range(4)])
    chex.assert_shape(batch, (len(cases),))


def _column_body(x: float) -> np.ndarray:
    """``[22, 3]``: every joint on one vertical line at (x, ., 0), so every capsule is vertical."""
    heights = np.linspace(0.0, 1.7, 22)
    return np.stack([np.full(22, x), heights, np.zeros(22)], axis=-1).astype(np.float32)


@pytest.mark.parametrize("variant", VARIANTS)
def test_two_bodies_of_known_overlap_give_the_known_depth(variant):
    radii = jnp.asarray(CT.NOMINAL_RADII_M)
    r_max = float(CT.NOMINAL_RADII_M.max())
    depth = variant(CT.body_depth)
    # Vertical capsules at x = 0 and x = dx: the thickest capsule overlaps its copy by 2 r - dx.
    for dx in (0.0, 0.05, 0.2):
        got = float(depth(jnp.asarray(_column_body(0.0)), jnp.asarray(_column_body(dx)), radii))
        np.testing.assert_allclose(got, max(2 * r_max - dx, 0.0), atol=1e-5)
    assert float(depth(jnp.asarray(_column_body(0.0)), jnp.asarray(_column_body(2 * r_max + 0.01)), radii)) == 0.0
    # Uniform radii: the depth is exactly the radii sum minus the gap.
    uniform = jnp.full((CT.NUM_SEGMENTS,), 0.05)
    got = float(depth(jnp.asarray(_column_body(0.0)), jnp.asarray(_column_body(0.07)), uniform))
    np.testing.assert_allclose(got, 0.1 - 0.07, atol=1e-5)


@pytest.mark.parametrize("variant", VARIANTS)
def test_scene_contact_separates_partners_from_others(variant):
    frames = 3
    r_max = float(CT.NOMINAL_RADII_M.max())
    # 0 and 1 partners standing in one place; 2 single, 0.1 m beside them in the last frame only.
    xs = np.array([[0.0, 0.0, 5.0], [0.0, 0.0, 5.0], [0.0, 0.0, 0.1]])  # [F, C]
    world = np.stack([np.stack([_column_body(x) for x in xs[:, c]]) for c in range(3)])  # [C, F, 22, 3]
    partner = jnp.asarray(np.tile([1, 0, -1], (frames, 1)))
    out = variant(CT.scene_contact)(jnp.asarray(world), partner, jnp.ones(3), jnp.asarray(CT.NOMINAL_RADII_M))
    chex.assert_shape(list(out), (3, frames))
    np.testing.assert_allclose(np.asarray(out.partner[:2]), 2 * r_max, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.partner_weight), [[1] * 3, [1] * 3, [0] * 3])
    want = np.zeros((3, frames))
    want[:, 2] = 2 * r_max - 0.1
    np.testing.assert_allclose(np.asarray(out.non_partner), want, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out.non_partner_weight), 1.0)
    share, mean = CT.contact_summary(out.non_partner, out.non_partner_weight)
    np.testing.assert_allclose([float(share), float(mean)], [1 / 3, (2 * r_max - 0.1) / 3], atol=1e-5)
    # An imaginary third character is never measured.
    out = CT.scene_contact(jnp.asarray(world), partner, jnp.asarray([1.0, 1.0, 0.0]), jnp.asarray(CT.NOMINAL_RADII_M))
    assert float(jnp.max(out.non_partner)) == 0.0 and float(jnp.sum(out.non_partner_weight)) == 0.0


@pytest.mark.skipif(not DUETS.is_dir(), reason="../shared/data/cmu_duets not present")
def test_real_salsa_partners_have_sized_radii_and_little_interpenetration():
    from mcia.data import cmu

    pair = cmu.load_pair(DUETS / "60_12_scaled.bvh", DUETS / "61_12_scaled.bvh").positions[:, :300:5]
    scale = CT.body_scale(pair)
    assert 1.2 < scale < 1.6, scale  # adult bodies
    radii = CT.bone_radii(pair)
    np.testing.assert_allclose(radii / CT.NOMINAL_RADII_M, scale / CT.NOMINAL_SCALE_M, rtol=1e-5)
    depth = np.asarray(jax.jit(CT.pair_depth)(jnp.asarray(pair), jnp.asarray(radii)))
    assert depth.shape == (pair.shape[1],) and np.isfinite(depth).all()
    assert (depth > CT.DEPTH_THRESHOLD_M).mean() < 0.2  # real dancers rarely pass through each other


def test_bad_shapes_are_clear_errors():
    with pytest.raises(ValueError, match="pair_depth.*\\[..., 2, frames, 22, 3\\]"):
        CT.pair_depth(jnp.zeros((3, 4, 22, 3)), CT.NOMINAL_RADII_M)
    with pytest.raises(ValueError, match="body_scale"):
        CT.body_scale(np.zeros((4, 21, 3)))
