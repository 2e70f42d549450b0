"""The model bundle: load what train() writes, the float16 shipped copy, sampling, clear errors."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcia import checkpoint
from mcia import representation as rep
from mcia.diffusion import SamplerConfig, pretrained
from mcia.diffusion.denoiser import DenoiserConfig
from mcia.diffusion.train import train, train_config_from_meta

FRAMES = 8


def synthetic_windows(n: int = 6, frames: int = FRAMES, seed: int = 0) -> np.ndarray:
    """``[n, 2, frames, 262]`` un-normalised windows of two stick figures drifting apart."""
    rng = np.random.default_rng(seed)
    body = rng.normal(scale=0.3, size=(22, 3)).astype(np.float32)
    body[:, 1] += 1.0
    rot = np.broadcast_to(np.eye(3, dtype=np.float32), (2, frames + 1, 22, 3, 3))
    out = []
    for i in range(n):
        t = np.arange(frames + 1, dtype=np.float32)[:, None, None] * 0.02 * (1 + i % 3)
        a = body + t * np.array([0, 0, 1.0], np.float32)
        b = body + np.array([0.0, 0, 0.8], np.float32) - t * np.array([1.0, 0, 0], np.float32)
        feats, _ = rep.window_features(jnp.asarray(np.stack([a, b])), jnp.asarray(rot))
        out.append(np.asarray(feats))
    return np.stack(out)


def train_tiny(out_dir, steps: int = 2, window: int = FRAMES) -> str:
    """A 2-step training run of a tiny denoiser; returns the path of its ``model.msgpack``."""
    data = synthetic_windows(frames=window)
    config = train_config_from_meta(dict(out=str(out_dir), window=window, width=32, blocks=1, heads=2, ffn=64,
                                         dropout=0.0, steps=steps, batch_size=4, warmup_steps=1, log_every=1,
                                         val_every=steps, ckpt_every=steps, val_windows=2, lr=1e-3))
    train(config, data, data[:0], rep.compute_norm_stats(data), progress=False,
          extra_meta={"data": {"test_pairs": ["05", "12"]}})
    return str(out_dir / "model.msgpack")


@pytest.fixture(scope="module")
def model_path(tmp_path_factory):
    return train_tiny(tmp_path_factory.mktemp("tiny") / "run")


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def test_load_what_train_writes(model_path):
    model = pretrained.load_model(model_path)
    raw, meta = checkpoint.load(model_path)
    assert model.config == DenoiserConfig(**meta["model"])
    assert model.config.width == 32 and model.motion_types == ("salsa",)
    assert model.meta["step"] == 2 and model.meta["train_config"]["data"]["window"] == FRAMES
    for got, want in zip(_leaves(model.params), _leaves(raw["params"])):
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(np.asarray(model.stats.std), raw["stats"]["std"])
    assert pretrained.motion_type_index(model, "salsa") == 0
    with pytest.raises(ValueError, match="boxing.*knows \\['salsa'\\]"):
        pretrained.motion_type_index(model, "boxing")


def test_float16_round_trip(model_path, tmp_path):
    model = pretrained.load_model(model_path)
    # Trained-like weights (the 2-step run leaves the zero-initialised layers near zero).
    noisy = jax.tree_util.tree_map(
        lambda a: a + 0.05 * jax.random.normal(jax.random.PRNGKey(a.size), a.shape), model.params
    )
    model = dataclasses.replace(model, params=noisy)
    path = pretrained.save_model_file(tmp_path / "ship" / "model.msgpack", model, {"note": "shipped"})
    raw, meta = checkpoint.load(path)
    assert {np.asarray(x).dtype for x in jax.tree_util.tree_leaves(raw["params"])} == {np.dtype(np.float16)}
    assert raw["stats"]["mean"].dtype == np.float32 and meta["params_dtype"] == "float16"
    back = pretrained.load_model(path)
    assert back.meta["note"] == "shipped" and back.meta["step"] == 2 and back.config == model.config
    for got, want in zip(_leaves(back.params), _leaves(model.params)):
        assert got.dtype == np.float32
        np.testing.assert_allclose(got, want, rtol=1e-3, atol=1e-4)
    float32_copy = checkpoint.save(tmp_path / "f32.msgpack", {"params": model.params, "stats": raw["stats"]}, meta)
    assert path.stat().st_size < 0.6 * float32_copy.stat().st_size
    # The shipped model predicts almost what the float32 one does.
    x = jax.random.normal(jax.random.PRNGKey(0), (1, 2, FRAMES, 262))
    t = jnp.array([500])
    c = jnp.array([0])
    a = pretrained.denoise_fn(model)(x, t, c)
    b = pretrained.denoise_fn(back)(x, t, c)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=2e-2 * float(np.abs(np.asarray(a)).max()) + 1e-5)


def test_sample_batch_is_a_jitted_vmap(model_path):
    model = pretrained.load_model(model_path)
    config = SamplerConfig(num_steps=2)
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    observed = jnp.asarray(rep.normalize(synthetic_windows(3), model.stats))
    mask = jnp.zeros((3, 2, FRAMES, 1)).at[:, :, :2].set(1.0)
    out = pretrained.sample_batch(model, keys, observed, mask, 0, config)
    assert out.shape == (3, 2, FRAMES, 262) and np.all(np.isfinite(np.asarray(out)))
    np.testing.assert_array_equal(np.asarray(out[:, :, :2]), np.asarray(observed[:, :, :2]))  # inpainted
    again = pretrained.sample_batch(model, keys, observed, mask, 0, config)
    np.testing.assert_array_equal(np.asarray(out), np.asarray(again))
    assert not np.allclose(np.asarray(out[0, :, 2:]), np.asarray(out[1, :, 2:]))  # one key each


def test_missing_file_says_how_to_train(tmp_path):
    with pytest.raises(FileNotFoundError, match="experiments.train_diffusion"):
        pretrained.load_model(tmp_path / "none.msgpack")
    assert pretrained.DEFAULT_MODEL_PATH.parts[-3:] == ("assets", "salsa", "model.msgpack")


def test_bad_files_are_clear_errors(model_path, tmp_path):
    raw, meta = checkpoint.load(model_path)
    wrong = dict(meta, model=dict(meta["model"], width=64))
    checkpoint.save(tmp_path / "wrong.msgpack", raw, wrong)
    with pytest.raises(ValueError, match="wrong.msgpack.*shape"):
        pretrained.load_model(tmp_path / "wrong.msgpack")
    checkpoint.save(tmp_path / "nometa.msgpack", raw, {"step": 1})
    with pytest.raises(ValueError, match="no 'model'"):
        pretrained.load_model(tmp_path / "nometa.msgpack")
    types = dict(meta, motion_types=["salsa", "boxing"])
    checkpoint.save(tmp_path / "types.msgpack", raw, types)
    with pytest.raises(ValueError, match="2 motion types"):
        pretrained.load_model(tmp_path / "types.msgpack")


def test_model_is_a_pytree_with_static_config(model_path):
    model = pretrained.load_model(model_path)
    leaves, tree = jax.tree_util.tree_flatten(model)
    assert len(leaves) == len(jax.tree_util.tree_leaves(model.params)) + 2
    rebuilt = jax.tree_util.tree_unflatten(tree, leaves)
    assert rebuilt.config == model.config and rebuilt.motion_types == model.motion_types
    assert json.loads(rebuilt.meta_json)["step"] == 2
    total = jax.jit(lambda m: sum(jnp.sum(x) for x in jax.tree_util.tree_leaves(m.params)))(model)
    assert np.isfinite(float(total))
