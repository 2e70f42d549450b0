"""Tests of mcia.representation on synthetic two-person motion built by forward kinematics."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from absl.testing import absltest

from mcia import representation as rep
from mcia.data.skeleton import BONES, FOOT_JOINTS, NUM_JOINTS, PELVIS, SMPL_PARENTS


# Rest offsets (metres) of a left/right-symmetric SMPL-like figure facing +Z, left at +X.
_HALF = {
    1: (0.10, -0.09, 0.0), 3: (0.0, 0.10, 0.0), 4: (0.0, -0.38, 0.0), 6: (0.0, 0.13, 0.0),
    7: (0.0, -0.40, 0.0), 9: (0.0, 0.05, 0.0), 10: (0.0, -0.05, 0.12), 12: (0.0, 0.21, 0.0),
    13: (0.07, 0.12, 0.0), 15: (0.0, 0.09, 0.05), 16: (0.10, 0.02, 0.0), 18: (0.26, 0.0, 0.0),
    20: (0.25, 0.0, 0.0),
}
_RIGHT_OF = {2: 1, 5: 4, 8: 7, 11: 10, 14: 13, 17: 16, 19: 18, 21: 20}
OFFSETS = np.zeros((NUM_JOINTS, 3), np.float32)
for _j, _o in _HALF.items():
    OFFSETS[_j] = _o
for _r, _l in _RIGHT_OF.items():
    OFFSETS[_r] = OFFSETS[_l] * np.array([-1.0, 1.0, 1.0])


def axis_angle_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rodrigues: ``[..., 3]`` -> ``[..., 3, 3]``."""
    angle = np.linalg.norm(v, axis=-1, keepdims=True)[..., None]
    k = v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)
    kx, ky, kz = k[..., 0], k[..., 1], k[..., 2]
    zero = np.zeros_like(kx)
    cross = np.stack(
        [np.stack([zero, -kz, ky], -1), np.stack([kz, zero, -kx], -1), np.stack([-ky, kx, zero], -1)],
        -2,
    )
    eye = np.broadcast_to(np.eye(3), cross.shape)
    return eye + np.sin(angle) * cross + (1 - np.cos(angle)) * (cross @ cross)


def forward_kinematics(root_pos, rotations, offsets=OFFSETS):
    """``root_pos [..., 3]``, ``rotations [..., 22, 3, 3]`` (0 world, others local) -> positions."""
    world_rot = [rotations[..., 0, :, :]]
    pos = [root_pos]
    for j in range(1, NUM_JOINTS):
        p = SMPL_PARENTS[j]
        pos.append(pos[p] + np.einsum("...ij,j->...i", world_rot[p], offsets[j]))
        world_rot.append(world_rot[p] @ rotations[..., j, :, :])
    return np.stack(pos, axis=-2)


def synthetic_window(seed: int = 0, frames: int = 9):
    """Two persons, ``frames`` frames: random-walk root, random yaw, small joint rotations.

    Returns world ``positions [2, frames, 22, 3]``, ``rotations [2, frames, 22, 3, 3]``.
    """
    rng = np.random.default_rng(seed)
    yaw0 = rng.uniform(-np.pi, np.pi, size=(2, 1))
    yaw = yaw0 + np.cumsum(rng.normal(0, 0.05, size=(2, frames)), axis=1)
    tilt = rng.normal(0, 0.05, size=(2, frames, 3))
    root_rot = axis_angle_to_matrix(yaw[..., None] * np.array([0.0, 1.0, 0.0])) @ axis_angle_to_matrix(tilt)
    local = axis_angle_to_matrix(rng.normal(0, 0.3, size=(2, frames, NUM_JOINTS, 3)))
    local[:, :, 0] = root_rot
    start = np.stack([rng.uniform(-3, 3, 3), rng.uniform(-3, 3, 3)]) * np.array([1.0, 0.0, 1.0])
    start[:, 1] = 0.95
    root = start[:, None] + np.cumsum(rng.normal(0, 0.03, size=(2, frames, 3)), axis=1) * np.array(
        [1.0, 0.1, 1.0]
    )
    positions = forward_kinematics(root, local)
    return positions.astype(np.float32), local.astype(np.float32)


def bone_lengths(positions):
    return np.stack(
        [np.linalg.norm(positions[..., c, :] - positions[..., p, :], axis=-1) for c, p in BONES], -1
    )


class RotationTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_6d_round_trip(self):
        rot = axis_angle_to_matrix(np.random.default_rng(1).normal(0, 1.5, (5, 7, 3))).astype(np.float32)
        d6 = self.variant(rep.rotation_6d)(rot)
        chex.assert_shape(d6, (5, 7, 6))
        np.testing.assert_allclose(d6[..., :3], rot[..., :, 0], atol=0)
        back = self.variant(rep.rotation_6d_to_matrix)(d6)
        np.testing.assert_allclose(back, rot, atol=1e-5)

    def test_6d_to_matrix_orthonormalises(self):
        d6 = jnp.array([2.0, 0.1, 0.0, 0.3, 3.0, 0.2])
        r = rep.rotation_6d_to_matrix(d6)
        np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-6)
        np.testing.assert_allclose(jnp.linalg.det(r), 1.0, atol=1e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_rotate_y_sign(self):
        yaw = 0.7
        z = self.variant(rep.rotate_y)(jnp.array([0.0, 0.0, 1.0]), yaw)
        np.testing.assert_allclose(z, [np.sin(yaw), 0.0, np.cos(yaw)], atol=1e-6)
        np.testing.assert_allclose(rep.rotation_y(yaw) @ np.array([0.0, 0.0, 1.0]), z, atol=1e-6)


class CanonicalTest(chex.TestCase):
    def test_rest_pose_faces_plus_z(self):
        rest = forward_kinematics(np.zeros(3), np.broadcast_to(np.eye(3), (NUM_JOINTS, 3, 3)))
        np.testing.assert_allclose(rep.facing_direction(jnp.asarray(rest)), [0.0, 0.0, 1.0], atol=1e-6)

    @chex.variants(with_jit=True, without_jit=True)
    def test_canonicalize(self):
        pos, rot = synthetic_window(0)
        cpos, crot, frame = self.variant(rep.canonicalize)(pos, rot)
        chex.assert_shape(cpos, pos.shape)
        chex.assert_shape(crot, rot.shape)
        np.testing.assert_allclose(cpos[0, 0, PELVIS, [0, 2]], [0.0, 0.0], atol=1e-5)
        np.testing.assert_allclose(rep.facing_direction(cpos[0, 0]), [0.0, 0.0, 1.0], atol=1e-5)
        # heights untouched, partner distance and every bone length preserved
        np.testing.assert_allclose(cpos[..., 1], pos[..., 1], atol=1e-6)
        dist = lambda p: np.linalg.norm(p[0, :, PELVIS] - p[1, :, PELVIS], axis=-1)
        np.testing.assert_allclose(dist(np.asarray(cpos)), dist(pos), atol=1e-5)
        np.testing.assert_allclose(bone_lengths(np.asarray(cpos)), bone_lengths(pos), atol=1e-5)
        # the rotated root rotation still drives FK to the canonical positions
        refk = forward_kinematics(np.asarray(cpos[:, :, PELVIS]), np.asarray(crot))
        np.testing.assert_allclose(refk, cpos, atol=1e-5)
        np.testing.assert_allclose(crot[:, :, 1:], rot[:, :, 1:], atol=0)
        np.testing.assert_allclose(frame.origin[1], 0.0, atol=0)

    @chex.variants(with_jit=True, without_jit=True)
    def test_to_world_inverts_to_canonical(self):
        pos, _ = synthetic_window(2)
        frame = rep.canonical_frame(jnp.asarray(pos))
        back = self.variant(lambda p, f: rep.to_world(rep.to_canonical(p, f), f))(pos, frame)
        np.testing.assert_allclose(back, pos, atol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_batched_frames(self):
        # A frame per leading index: yaw [2], origin [2, 3] against points [2, 5, 3].
        pts = jnp.asarray(np.random.default_rng(3).normal(size=(2, 5, 3)), jnp.float32)
        frame = rep.CanonicalFrame(jnp.array([0.3, -1.2]), jnp.array([[1.0, 0.5, 2.0], [-1.0, 0.0, 0.0]]))
        got = self.variant(rep.to_canonical)(pts, frame)
        for i in range(2):
            one = rep.CanonicalFrame(frame.yaw[i], frame.origin[i])
            np.testing.assert_allclose(got[i], rep.to_canonical(pts[i], one), atol=1e-6)
        np.testing.assert_allclose(rep.to_world(got, frame), pts, atol=1e-5)

    def test_gradients_finite(self):
        pos, _ = synthetic_window(4)
        cpos, _, _ = rep.canonicalize(jnp.asarray(pos))

        def hips_world(world_positions, canonical_positions):
            # Guidance-style: canonical x0 back to the world with a frame from observed frames.
            frame = rep.canonical_frame(world_positions)
            world = rep.to_world(canonical_positions, frame)
            return jnp.sum(jnp.linalg.norm(world[0, :, PELVIS, ::2] - world[1, :, PELVIS, ::2], axis=-1))

        g_world, g_canon = jax.jit(jax.grad(hips_world, argnums=(0, 1)))(jnp.asarray(pos), cpos)
        assert np.all(np.isfinite(g_world)) and np.all(np.isfinite(g_canon))
        assert np.abs(g_canon).sum() > 0
        g = jax.jit(jax.grad(lambda p: jnp.sum(rep.window_features(p, None)[0] ** 2)))(jnp.asarray(pos))
        assert np.all(np.isfinite(g))


class FeatureTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_round_trip_and_velocities(self):
        pos, rot = synthetic_window(5, frames=9)
        feats, frame = self.variant(rep.window_features)(pos, rot)
        chex.assert_shape(feats, (2, 8, rep.FEATURE_DIM))
        back = rep.to_world(rep.features_to_positions(feats), frame)
        np.testing.assert_allclose(back, pos[:, :-1], atol=1e-5)
        cpos = rep.features_to_positions(feats)
        vel = rep.features_to_velocities(feats)
        np.testing.assert_allclose(cpos[:, 1:], cpos[:, :-1] + vel[:, :-1], atol=1e-5)
        # the last velocity reaches the extra (F+1-th) frame
        np.testing.assert_allclose(
            rep.to_world(cpos[:, -1] + vel[:, -1], frame), pos[:, -1], atol=1e-5
        )
        np.testing.assert_allclose(rep.features_to_rotations(feats), rot[:, :-1, 1:], atol=1e-5)

    def test_vmap_over_windows(self):
        (p0, r0), (p1, r1) = synthetic_window(14), synthetic_window(15)
        feats, frames = jax.jit(jax.vmap(rep.window_features))(np.stack([p0, p1]), np.stack([r0, r1]))
        chex.assert_shape([feats, frames.yaw, frames.origin], [(2, 2, 8, 262), (2,), (2, 3)])
        np.testing.assert_allclose(feats[1], rep.window_features(p1, r1)[0], atol=1e-5)
        back = rep.to_world(rep.features_to_positions(feats), frames)  # frame dims lead the points'
        np.testing.assert_allclose(back, np.stack([p0, p1])[:, :, :-1], atol=1e-5)

    def test_rotations_none_gives_identity(self):
        pos, _ = synthetic_window(6)
        feats = rep.motion_to_features(jnp.asarray(pos), None)
        np.testing.assert_allclose(rep.features_to_rotations(feats), np.broadcast_to(np.eye(3), (2, 8, 21, 3, 3)))

    @chex.variants(with_jit=True, without_jit=True)
    def test_foot_contacts(self):
        frames = 6
        pos = np.zeros((frames + 1, NUM_JOINTS, 3), np.float32)
        pos[:, FOOT_JOINTS[0], 1] = 0.05  # left ankle: still, low -> contact
        pos[:, FOOT_JOINTS[1], 1] = 0.02  # left toe: still, low -> contact
        pos[:, FOOT_JOINTS[2], 1] = 0.05  # right ankle: low but sliding 5 cm/frame -> none
        pos[:, FOOT_JOINTS[2], 2] = 0.05 * np.arange(frames + 1)
        pos[:, FOOT_JOINTS[3], 1] = 0.30  # right toe: still but lifted -> none
        contacts = self.variant(rep.foot_contacts)(pos)
        chex.assert_shape(contacts, (frames, 4))
        np.testing.assert_array_equal(contacts, np.tile([1.0, 1.0, 0.0, 0.0], (frames, 1)))
        # the same in the feature slice, with a person axis
        feats = rep.motion_to_features(jnp.asarray(np.stack([pos, pos])), None)
        np.testing.assert_array_equal(feats[..., rep.CONTACTS], np.tile([1.0, 1.0, 0.0, 0.0], (2, frames, 1)))

    def test_bad_shapes_raise(self):
        with pytest.raises(ValueError, match="22, 3"):
            rep.motion_to_features(jnp.zeros((2, 5, 21, 3)), None)
        with pytest.raises(ValueError, match="262"):
            rep.features_to_positions(jnp.zeros((2, 5, 261)))
        with pytest.raises(ValueError, match="2, frames"):
            rep.canonical_frame(jnp.zeros((3, 5, 22, 3)))
        with pytest.raises(ValueError, match="262"):
            rep.compute_norm_stats(np.zeros((4, 10)))


class NormTest(chex.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_round_trip_and_floor(self):
        pos, rot = synthetic_window(7)
        feats, _ = rep.window_features(jnp.asarray(pos), jnp.asarray(rot))
        batch = np.stack([np.asarray(feats), np.asarray(feats) * 1.1 + 0.2])  # [N=2, 2, F, 262]
        batch[..., 140] = 0.5  # a constant feature
        stats = rep.compute_norm_stats(batch)
        chex.assert_shape([stats.mean, stats.std], [(262,), (262,)])
        assert stats.std[140] == np.float32(rep.DEFAULT_MIN_STD)
        np.testing.assert_allclose(stats.mean[3], batch[..., 3].mean(), rtol=1e-5)
        x = self.variant(rep.normalize)(batch, stats)
        assert np.all(np.isfinite(x)) and np.all(x[..., 140] == 0)
        np.testing.assert_allclose(self.variant(rep.denormalize)(x, stats), batch, atol=1e-5)
        # over all samples, persons and frames: unit variance where the floor is not hit
        live = np.asarray(stats.std) > rep.DEFAULT_MIN_STD
        np.testing.assert_allclose(np.asarray(x).reshape(-1, 262)[:, live].std(0), 1.0, atol=1e-3)


class AugmentTest(chex.TestCase):
    def _window(self, seed):
        pos, rot = synthetic_window(seed, frames=9)
        return pos, rot, rep.window_features(jnp.asarray(pos), jnp.asarray(rot))[0]

    @chex.variants(with_jit=True, without_jit=True)
    def test_mirror_twice_is_identity_and_stays_canonical(self):
        _, _, feats = self._window(8)
        mirror = self.variant(rep.mirror_features)
        once = mirror(feats)
        np.testing.assert_array_equal(mirror(once), feats)
        assert not np.allclose(once, feats)
        mpos = rep.features_to_positions(once)
        np.testing.assert_allclose(mpos[0, 0, PELVIS, [0, 2]], [0.0, 0.0], atol=1e-5)
        np.testing.assert_allclose(rep.facing_direction(mpos[0, 0]), [0.0, 0.0, 1.0], atol=1e-5)
        np.testing.assert_allclose(bone_lengths(np.asarray(mpos)), bone_lengths(np.asarray(rep.features_to_positions(feats))), atol=1e-5)

    def test_mirror_features_matches_mirrored_world_motion(self):
        pos, rot, feats = self._window(9)
        mpos, mrot = rep.mirror_motion(jnp.asarray(pos), jnp.asarray(rot))
        # the M R M rule: FK of mirrored rotations (symmetric offsets) gives the mirrored positions
        np.testing.assert_allclose(forward_kinematics(np.asarray(mpos[..., 0, :]), np.asarray(mrot)), mpos, atol=1e-5)
        expected, _ = rep.window_features(mpos, mrot)
        np.testing.assert_allclose(rep.mirror_features(feats), expected, atol=1e-5)

    @chex.variants(with_jit=True, without_jit=True)
    def test_swap(self):
        pos, rot, feats = self._window(10)
        swap = self.variant(rep.swap_persons)
        once = swap(feats)
        spos = rep.features_to_positions(once)
        np.testing.assert_allclose(spos[0, 0, PELVIS, [0, 2]], [0.0, 0.0], atol=1e-5)
        np.testing.assert_allclose(rep.facing_direction(spos[0, 0]), [0.0, 0.0, 1.0], atol=1e-5)
        # same as building the window from the world with the persons swapped
        expected, _ = rep.window_features(jnp.asarray(pos[::-1]), jnp.asarray(rot[::-1]))
        np.testing.assert_allclose(once, expected, atol=1e-5)
        np.testing.assert_allclose(swap(once), feats, atol=1e-5)

    def test_swap_batched(self):
        _, _, a = self._window(11)
        _, _, b = self._window(12)
        both = rep.swap_persons(jnp.stack([a, b]))
        np.testing.assert_allclose(both[1], rep.swap_persons(b), atol=1e-6)

    def test_augment(self):
        _, _, feats = self._window(13)
        aug = jax.jit(jax.vmap(rep.augment, in_axes=(0, None)))
        out = aug(jax.random.split(jax.random.PRNGKey(0), 32), feats)
        chex.assert_shape(out, (32, 2, 8, 262))
        candidates = [feats, rep.mirror_features(feats), rep.swap_persons(feats), rep.swap_persons(rep.mirror_features(feats))]
        kinds = [int(np.argmin([np.abs(o - c).max() for c in candidates])) for o in np.asarray(out)]
        for o, k in zip(np.asarray(out), kinds):
            np.testing.assert_allclose(o, candidates[k], atol=1e-6)
        assert set(kinds) == {0, 1, 2, 3}  # all four outcomes occur in 32 draws
        np.testing.assert_array_equal(aug(jax.random.split(jax.random.PRNGKey(0), 32), feats), out)


if __name__ == "__main__":
    absltest.main()


def test_features_to_world_inverts_transform_features():
    feats = jax.random.normal(jax.random.PRNGKey(3), (2, 6, rep.FEATURE_DIM))
    frame = rep.CanonicalFrame(jnp.array(0.7), jnp.array([1.0, 0.0, -2.0]))
    back = jax.jit(rep.features_to_world)(rep.transform_features(feats, frame), frame)
    np.testing.assert_allclose(np.asarray(back), np.asarray(feats), atol=1e-5)
