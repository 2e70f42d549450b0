"""Observed-prefix conditioning: the training mask and the sampler's clean observed input."""

import jax
import jax.numpy as jnp
import numpy as np

from mcia.diffusion import sampler as smp
from mcia.diffusion.train import TrainConfig, prefix_mask


def test_prefix_mask_shares_and_shape():
    config = TrainConfig(prefix_prob=0.5, prefix_frames=10)
    m = np.asarray(jax.jit(lambda k: prefix_mask(k, (4000, 2, 40, 262), config))(jax.random.PRNGKey(0)))
    assert m.shape == (4000, 2, 40, 1)
    assert np.all(m[:, :, 10:] == 0)  # only the prefix
    per_person = m[:, :, :10, 0].max(axis=2)  # [B, 2]
    both = (per_person.sum(axis=1) == 2).mean()
    one = (per_person.sum(axis=1) == 1).mean()
    assert abs(both - 0.375) < 0.03 and abs(one - 0.125) < 0.02
    assert np.all(m[:, :, :10].min(axis=2) == m[:, :, :10].max(axis=2))  # whole prefix or nothing
    none = TrainConfig(prefix_prob=0.0)
    assert float(prefix_mask(jax.random.PRNGKey(1), (64, 2, 40, 262), none).sum()) == 0.0


def test_sampler_feeds_observed_frames_clean():
    # A denoiser that copies its input's first frame to every frame: with the observed frame fed
    # clean, the unobserved frames end exactly at the observed value; fed noised, they do not.
    def copy_first(x, t, c):
        return jnp.broadcast_to(x[..., :1, :], x.shape)  # x is [B, 2, F, 262]

    observed = jnp.full((2, 6, 262), 0.7)
    mask = jnp.zeros((2, 6, 1)).at[:, :1].set(1.0)
    key = jax.random.PRNGKey(0)
    clean = smp.sample(copy_first, key, observed, mask, smp.SamplerConfig(num_steps=1, clean_observed=True, decode="positions"), 0)
    noisy = smp.sample(copy_first, key, observed, mask, smp.SamplerConfig(num_steps=1, clean_observed=False, decode="positions"), 0)
    np.testing.assert_allclose(np.asarray(clean), 0.7, atol=1e-5)
    assert np.abs(np.asarray(noisy)[:, 1:] - 0.7).max() > 0.05


def _moving_pair(frames=12, speed=0.02, jump=0.0, at=5):
    """Features [2, frames, 262] of two stick bodies walking along +Z, optionally jumping by
    ``jump`` metres along +X from frame ``at`` on (a seam)."""
    from mcia import representation as rep

    rng = np.random.default_rng(0)
    body = rng.normal(scale=0.2, size=(22, 3)).astype(np.float32) + np.array([0, 1.0, 0], np.float32)
    t = np.arange(frames + 1, dtype=np.float32)[:, None, None]
    a = body[None] + t * np.array([0, 0, speed], np.float32)
    a[at:] += np.array([jump, 0, 0], np.float32)
    b = a + np.array([0.0, 0, 0.8], np.float32)
    return np.asarray(rep.motion_to_features(jnp.asarray(np.stack([a, b])), None))


def test_seam_blend_continues_the_observed_motion():
    from mcia import representation as rep

    stats = rep.NormStats(np.zeros(262, np.float32), np.ones(262, np.float32))
    h, blend = 5, 6
    smooth = _moving_pair()
    jumped = _moving_pair(jump=0.3, at=h)
    mask = jnp.zeros((2, 12, 1)).at[:, :h].set(1.0)
    out = np.asarray(jax.jit(lambda x, o: smp.align_to_observed(x, o, mask, stats, blend))(
        jnp.asarray(jumped), jnp.asarray(smooth)))
    pos = np.asarray(rep.features_to_positions(jnp.asarray(out)))
    want = np.asarray(rep.features_to_positions(jnp.asarray(smooth)))
    # The first generated frame continues the observed motion; after the blend the generated
    # motion is its own again; in between a smooth fade.
    np.testing.assert_allclose(pos[:, h], want[:, h], atol=1e-5)
    np.testing.assert_allclose(pos[:, h + blend:], np.asarray(rep.features_to_positions(jnp.asarray(jumped)))[:, h + blend:],
                               atol=1e-5)
    np.testing.assert_allclose(out[:, :h], jumped[:, :h], atol=1e-6)  # observed frames untouched
    step = np.linalg.norm(np.diff(pos[..., 0, :], axis=1), axis=-1)  # pelvis steps
    assert step.max() < 0.02 + 0.3 * 1.5 / blend + 1e-3  # no jump: at most the fade's peak slope
    # Velocities stay the position differences.
    vel = np.asarray(rep.features_to_velocities(jnp.asarray(out)))
    np.testing.assert_allclose(vel[:, h:-1], np.diff(pos, axis=1)[:, h:], atol=1e-5)
    # A person with nothing observed (a virtual partner) is left as it is.
    mask_a = jnp.zeros((2, 12, 1)).at[0, :h].set(1.0)
    out_a = np.asarray(smp.align_to_observed(jnp.asarray(jumped), jnp.asarray(smooth), mask_a, stats, blend))
    np.testing.assert_allclose(out_a[1], jumped[1], atol=1e-6)
