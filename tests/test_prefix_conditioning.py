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
    clean = smp.sample(copy_first, key, observed, mask, smp.SamplerConfig(num_steps=1, clean_observed=True), 0)
    noisy = smp.sample(copy_first, key, observed, mask, smp.SamplerConfig(num_steps=1, clean_observed=False), 0)
    np.testing.assert_allclose(np.asarray(clean), 0.7, atol=1e-5)
    assert np.abs(np.asarray(noisy)[:, 1:] - 0.7).max() > 0.05
