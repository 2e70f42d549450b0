"""Shared by the tests: random denoiser parameters without compiling the init."""

import jax
import jax.numpy as jnp
import numpy as np

from mcia.diffusion.denoiser import DenoiserConfig, InteractionDenoiser


def random_denoiser_params(config: DenoiserConfig, frames: int, seed: int = 0):
    """Random (trained-like, nowhere zero) parameters with the shapes ``InteractionDenoiser.init``
    gives for ``frames``-frame windows, built from ``jax.eval_shape`` (nothing is compiled)."""
    shapes = jax.eval_shape(lambda: InteractionDenoiser(config).init(
        jax.random.PRNGKey(0), jnp.zeros((1, 2, frames, config.feature_dim)), jnp.zeros((1,), jnp.int32),
        jnp.zeros((1,), jnp.int32), deterministic=True))
    rng = np.random.default_rng(seed)
    return jax.tree_util.tree_map(lambda s: jnp.asarray(rng.normal(0.0, 0.1, s.shape), jnp.float32), shapes)


def held_out_duets(tmp, source):
    """A small duet folder of links into ``source``: one training pair (trial 10) and the two
    default held-out pairs (05, 12). -> the folder."""
    import os
    from pathlib import Path

    duets = Path(tmp) / "duets"
    duets.mkdir()
    for trial in ("05", "10", "12"):
        for subject in ("60", "61"):
            os.symlink(Path(source) / f"{subject}_{trial}_scaled.bvh", duets / f"{subject}_{trial}_scaled.bvh")
    return duets

