"""Decoding a window's positions from its velocity features (SamplerConfig.decode)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcia import representation as rep
from mcia.data.skeleton import BONES, SMPL_PARENTS
from mcia.diffusion import sampler as smp

FRAMES = 12
H = 4


def _skeleton() -> np.ndarray:
    """A rest pose ``[22, 3]``: each joint 0.1-0.3 m from its parent in a fixed direction."""
    rng = np.random.default_rng(0)
    pose = np.zeros((22, 3))
    pose[0] = [0.0, 0.9, 0.0]
    for j in range(1, 22):
        d = rng.normal(size=3)
        pose[j] = pose[SMPL_PARENTS[j]] + rng.uniform(0.1, 0.3) * d / np.linalg.norm(d)
    return pose


def _walk(frames: int = FRAMES) -> np.ndarray:
    """Two persons walking on curved paths, ``[2, frames + 1, 22, 3]`` (rigid bodies)."""
    pose = _skeleton()
    t = np.arange(frames + 1)[:, None]
    out = []
    for p, (vx, vz) in enumerate([(0.02, 0.01), (-0.015, 0.025)]):
        path = np.concatenate([vx * t + 0.001 * t**2, 0 * t, vz * t + p], axis=1)  # [F+1, 3]
        out.append(pose[None] + path[:, None])
    return np.stack(out).astype(np.float32)


def _stats() -> rep.NormStats:
    rng = np.random.default_rng(1)
    return rep.NormStats(mean=rng.normal(size=262).astype(np.float32) * 0.1,
                         std=rng.uniform(0.5, 2.0, size=262).astype(np.float32))


def _decode(x, mask, stats):
    return jax.jit(lambda a, m: smp.integrate_velocities(a, m, stats))(x, mask)


def test_positions_follow_the_velocities_from_the_last_observed_frame():
    stats = _stats()
    truth = rep.motion_to_features(jnp.asarray(_walk()), None)  # [2, F, 262]
    # The prediction's positions are frozen after the prefix (what the trained models do); its
    # velocities are right: decoding recovers the true positions.
    pos = rep.features_to_positions(truth)
    frozen = jnp.concatenate([pos[:, :H], jnp.repeat(pos[:, H - 1 : H], FRAMES - H, axis=1)], axis=1)
    x = truth.at[..., rep.POSITIONS].set(frozen.reshape(2, FRAMES, 66))
    mask = jnp.zeros((2, FRAMES, 1)).at[:, :H].set(1.0)
    out = rep.denormalize(_decode(rep.normalize(x, stats), mask, stats), stats)
    np.testing.assert_allclose(rep.features_to_positions(out), pos, atol=1e-4)
    # Observed frames come back exactly; rotations and contacts are untouched.
    np.testing.assert_allclose(out[:, :H], x[:, :H], atol=1e-5)
    np.testing.assert_allclose(out[..., rep.VELOCITIES.stop:], x[..., rep.VELOCITIES.stop:], atol=1e-5)


def test_a_person_observing_nothing_starts_at_its_own_first_frame():
    stats = _stats()
    truth = rep.motion_to_features(jnp.asarray(_walk()), None)
    # Positions off by 0.3 m after A's prefix and after B's first frame.
    offset = jnp.zeros((2, FRAMES, 22, 3)).at[0, H:].set(0.3).at[1, 1:].set(0.3)
    x = truth.at[..., rep.POSITIONS].add(offset.reshape(2, FRAMES, 66))
    mask = jnp.zeros((2, FRAMES, 1)).at[0, :H].set(1.0)  # person B observes nothing
    out = rep.denormalize(_decode(rep.normalize(x, stats), mask, stats), stats)
    np.testing.assert_allclose(rep.features_to_positions(out), rep.features_to_positions(truth), atol=1e-4)


def test_bones_keep_the_window_median_length_and_velocities_match_positions():
    stats = _stats()
    truth = rep.motion_to_features(jnp.asarray(_walk()), None)
    rng = np.random.default_rng(2)
    noisy_vel = truth[..., rep.VELOCITIES] + 0.01 * rng.normal(size=(2, FRAMES, 66)).astype(np.float32)
    x = truth.at[..., rep.VELOCITIES].set(noisy_vel)
    mask = jnp.zeros((2, FRAMES, 1)).at[:, :H].set(1.0)
    out = rep.denormalize(_decode(rep.normalize(x, stats), mask, stats), stats)
    p = np.asarray(rep.features_to_positions(out))
    lengths = np.asarray(rep.bone_lengths(rep.features_to_positions(truth)))  # rigid: the same every frame
    np.testing.assert_allclose(np.asarray(rep.bone_lengths(jnp.asarray(p)))[:, H:], lengths[:, H:], atol=1e-4)
    # The generated frames' velocities are the differences of the decoded positions.
    v = np.asarray(rep.features_to_velocities(out))
    np.testing.assert_allclose(v[:, H:-1], p[:, H + 1:] - p[:, H:-1], atol=1e-4)
    # and the seam follows the observed velocity: p[H] = p[H-1] + v[H-1] up to the bone reset.
    assert np.abs(p[:, H, 0] - (p[:, H - 1, 0] + v[:, H - 1, 0])).max() < 1e-4  # the pelvis exactly


def test_relength_bones_sets_each_length():
    pose = jnp.asarray(_skeleton(), jnp.float32)
    lengths = jnp.linspace(0.1, 0.5, len(BONES))
    out = smp.relength_bones(pose, lengths)
    np.testing.assert_allclose(rep.bone_lengths(out), lengths, atol=1e-5)
    np.testing.assert_allclose(out[0], pose[0])


def test_decode_needs_stats_and_a_known_mode():
    with pytest.raises(ValueError, match="stats"):
        smp.window_decoder(jnp.zeros((1, 2, FRAMES, 1)), None, smp.SamplerConfig())
    assert smp.window_decoder(jnp.zeros((1, 2, FRAMES, 1)), None, smp.SamplerConfig(decode="positions")) is None
    with pytest.raises(ValueError, match="decode"):
        smp.SamplerConfig(decode="rotations")


def test_a_ramped_rigid_step_survives_decoding_and_leaves_the_seam():
    from mcia.interaction.guidance import rigid_precondition

    stats = _stats()
    x = rep.normalize(rep.motion_to_features(jnp.asarray(_walk()), None), stats)
    mask = jnp.zeros((2, FRAMES, 1)).at[:, :H].set(1.0)
    # A gradient on the pelvis's x only, the same on every generated frame: a push of 1 cm.
    grad = jnp.zeros_like(x).at[:, H:, 0].set(0.01 * stats.std[0])
    ramp = 4
    step = jax.jit(lambda g: rigid_precondition(g, stats, 0.0, H, ramp))(grad)
    before = rep.features_to_positions(rep.denormalize(_decode(x, mask, stats), stats))
    after = rep.features_to_positions(rep.denormalize(_decode(x + step * (1 - mask), mask, stats), stats))
    moved = np.asarray(after - before)[..., 0]  # [2, F, 22] x shift of every joint
    np.testing.assert_allclose(moved[:, :H + 1], 0.0, atol=1e-5)  # observed frames and the seam stay
    np.testing.assert_allclose(moved[:, H + ramp:], 0.01, atol=1e-4)  # the whole body, after the ramp
    assert np.all(np.diff(moved[:, H:H + ramp + 1, 0], axis=1) >= -1e-6)  # growing in between


def test_foot_lock_holds_a_planted_foot_and_moves_the_body_about_it():
    from mcia.data.skeleton import FOOT_JOINTS

    stats = _stats()
    truth = rep.motion_to_features(jnp.asarray(_walk()), None)  # rigid bodies sliding on the ground
    # Person A's left ankle marked planted on every step, person B's feet never.
    contacts = jnp.zeros((2, FRAMES, 4)).at[0, :, 0].set(1.0)
    x = rep.normalize(truth.at[..., rep.CONTACTS].set(contacts), stats)
    mask = jnp.zeros((2, FRAMES, 1)).at[:, :H].set(1.0)

    def decode(lock):
        out = jax.jit(lambda a, m: smp.integrate_velocities(a, m, stats, foot_lock=lock))(x, mask)
        return np.asarray(rep.features_to_positions(rep.denormalize(out, stats)))

    free, locked, half = decode(0.0), decode(1.0), decode(0.5)
    ankle = FOOT_JOINTS[0]
    walk = np.asarray(rep.features_to_positions(truth))
    np.testing.assert_allclose(free, walk, atol=1e-4)  # no lock: the velocities as they are
    # A's planted ankle stays on the ground where the prefix left it; its height follows the motion.
    np.testing.assert_allclose(locked[0, H:, ankle, [0, 2]].T, np.repeat(walk[0, H - 1:H, ankle, [0, 2]].T, FRAMES - H, 0),
                               atol=1e-4)
    np.testing.assert_allclose(locked[0, :, :, 1], walk[0, :, :, 1], atol=1e-4)
    # the body moved rigidly about it (the pose is the walk's); half a lock halves each step's slide.
    np.testing.assert_allclose(locked[0] - locked[0, :, :1], walk[0] - walk[0, :, :1], atol=1e-4)
    slide = lambda p: np.linalg.norm(np.diff(p[0, H - 1:, ankle, [0, 2]].T, axis=0), axis=-1)  # noqa: E731
    np.testing.assert_allclose(slide(half), 0.5 * slide(free), atol=1e-4)
    # B has no foot planted: untouched by any lock; observed frames untouched.
    np.testing.assert_allclose(locked[1], free[1], atol=1e-5)
    np.testing.assert_allclose(locked[:, :H], walk[:, :H], atol=1e-5)
    with pytest.raises(ValueError, match="decode_foot_lock"):
        smp.SamplerConfig(decode_foot_lock=1.5)
