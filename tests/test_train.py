"""Training loop: the loss falls on a tiny batch, checkpoints round-trip, resume continues, NaN stops."""

import csv
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcia import checkpoint
from mcia import representation as rep
from mcia.diffusion.train import init_state, train, train_config_from_meta
from mcia.diffusion.denoiser import InteractionDenoiser


def _synthetic_windows(n=8, frames=8, seed=0):
    """Tiny canonical windows of two walking stick figures (real-looking positions)."""
    rng = np.random.default_rng(seed)
    base = rng.normal(scale=0.3, size=(22, 3)).astype(np.float32)
    base[:, 1] += 1.0
    out = []
    for i in range(n):
        t = np.arange(frames + 1)[:, None, None] * 0.02 * (1 + i % 3)
        a = base + t * np.array([0, 0, 1.0], np.float32)
        b = base + np.array([0.0, 0, 0.8], np.float32) - t * np.array([1.0, 0, 0], np.float32)
        pos = np.stack([a, b]).astype(np.float32)  # [2, F+1, 22, 3]
        rot = np.broadcast_to(np.eye(3, dtype=np.float32), pos.shape[:-1] + (3, 3))
        feats, _ = rep.window_features(jnp.asarray(pos), jnp.asarray(rot))
        out.append(np.asarray(feats))
    return np.stack(out)


def _tiny(tmp_path, **kw):
    base = dict(out=str(tmp_path / "run"), window=8, width=32, blocks=1, heads=2, ffn=64, dropout=0.0,
                steps=4, batch_size=4, warmup_steps=1, log_every=1, val_every=2, ckpt_every=2,
                val_windows=4, lr=1e-3)
    base.update(kw)
    return train_config_from_meta(base)  # the flat field names are read into the nested config


def test_loss_falls_when_overfitting_a_tiny_batch(tmp_path):
    data = _synthetic_windows(4)
    stats = rep.compute_norm_stats(data)
    cfg = _tiny(tmp_path, steps=150, log_every=10, val_every=1000, ckpt_every=1000, lr=3e-3)
    train(cfg, data, data[:0], stats, progress=False)
    with open(tmp_path / "run" / "log.csv") as f:
        losses = [float(r["loss"]) for r in csv.DictReader(f)]
    assert losses[-1] < 0.5 * losses[0], losses


def test_checkpoint_round_trip(tmp_path):
    cfg = _tiny(tmp_path)
    model = InteractionDenoiser(cfg.denoiser_config(1))
    state = init_state(cfg, model, jax.random.PRNGKey(0))
    checkpoint.save(tmp_path / "c.msgpack", state, {"hello": 1})
    zero = jax.tree_util.tree_map(jnp.zeros_like, state)
    back, meta = checkpoint.load(tmp_path / "c.msgpack", zero)
    assert meta == {"hello": 1}
    for a, b in zip(jax.tree_util.tree_leaves(state), jax.tree_util.tree_leaves(back)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_damaged_checkpoint_is_a_clear_error(tmp_path):
    p = tmp_path / "bad.msgpack"
    p.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.msgpack"):
        checkpoint.load(p)


def test_resume_continues_step_count_and_curve(tmp_path):
    data = _synthetic_windows(6)
    stats = rep.compute_norm_stats(data)
    cfg = _tiny(tmp_path, steps=2)
    train(cfg, data[:4], data[4:], stats, progress=False)
    cfg2 = dataclasses.replace(cfg, steps=4)
    record = train(cfg2, data[:4], data[4:], stats, progress=False)
    assert record["steps"] == 4
    with open(tmp_path / "run" / "log.csv") as f:
        steps = [int(r["step"]) for r in csv.DictReader(f)]
    assert steps == [1, 2, 3, 4]
    assert (tmp_path / "run" / "loss.png").exists()
    _, meta = checkpoint.load(tmp_path / "run" / "model.msgpack")
    assert meta["step"] == 4 and meta["motion_types"] == ["salsa"]


def test_nan_guard_stops_and_keeps_last_good_checkpoint(tmp_path):
    data = _synthetic_windows(4)
    stats = rep.compute_norm_stats(data)
    cfg = _tiny(tmp_path, steps=2)
    train(cfg, data, data[:0], stats, progress=False)
    bad = data.copy()
    bad[:] = np.nan
    with pytest.raises(FloatingPointError, match="last good checkpoint at step 2"):
        train(dataclasses.replace(cfg, steps=4), bad, data[:0], stats, progress=False)
    _, meta = checkpoint.load(tmp_path / "run" / "checkpoint.msgpack")
    assert meta["step"] == 2


def test_other_model_config_refuses_to_resume(tmp_path):
    data = _synthetic_windows(4)
    stats = rep.compute_norm_stats(data)
    cfg = _tiny(tmp_path, steps=2)
    train(cfg, data, data[:0], stats, progress=False)
    with pytest.raises(ValueError, match="another model config"):
        train(dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, width=64), steps=3), data, data[:0], stats, progress=False)
