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


def test_keep_every_leaves_a_model_per_kept_step_for_the_curves(tmp_path):
    """``keep_every`` 2 over 4 steps (resumed once): model_000002 and model_000004 beside the latest,
    each the EMA model of its step (the latest equals the last kept one); a negative value is named."""
    data = _synthetic_windows(6)
    stats = rep.compute_norm_stats(data)
    cfg = _tiny(tmp_path, steps=3, keep_every=2, ckpt_every=3)
    train(cfg, data[:4], data[4:], stats, progress=False)
    train(dataclasses.replace(cfg, steps=4), data[:4], data[4:], stats, progress=False)
    run = tmp_path / "run"
    assert sorted(p.name for p in run.glob("model_*.msgpack")) == ["model_000002.msgpack", "model_000004.msgpack"]
    kept2, meta2 = checkpoint.load(run / "model_000002.msgpack")
    kept4, meta4 = checkpoint.load(run / "model_000004.msgpack")
    latest, meta = checkpoint.load(run / "model.msgpack")
    assert (meta2["step"], meta4["step"], meta["step"]) == (2, 4, 4)
    for a, b in zip(jax.tree_util.tree_leaves(kept4), jax.tree_util.tree_leaves(latest)):
        np.testing.assert_array_equal(a, b)
    assert any(not np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves(kept2),
                                                         jax.tree_util.tree_leaves(latest)))
    with pytest.raises(ValueError, match="keep_every must be >= 0"):
        dataclasses.replace(cfg, keep_every=-1)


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


# ----------------------------------------------------------------------------- the integrated loss terms

variants = pytest.mark.parametrize("variant", [lambda f: f, jax.jit], ids=["eager", "jit"])


def _loss_batch(frames=8):
    x = _synthetic_windows(2, frames=frames)  # [2, 2, F, 262]
    stats = rep.compute_norm_stats(x)
    return jnp.asarray(x), stats


def test_integrate_reproduces_positions_from_their_velocities():
    from mcia.diffusion.losses import integrate

    x, _ = _loss_batch()
    pos, vel = rep.features_to_positions(x), rep.features_to_velocities(x)
    np.testing.assert_allclose(np.asarray(integrate(pos[:, :, 0], vel)), np.asarray(pos), atol=1e-5)


@variants
def test_integrated_terms_see_a_velocity_bias_and_not_the_position_channel(variant):
    from mcia.diffusion.losses import LossWeights, diffusion_loss

    x, stats = _loss_batch()
    frames, t = x.shape[2], jnp.array([10, 500])
    target = rep.normalize(x, stats)
    loss = variant(lambda p, m=None: diffusion_loss(p, target, t, stats, LossWeights(integrated=2.0), m))
    same = loss(target)
    assert abs(float(same.integrated)) < 1e-9 and abs(float(same.integrated_distance_map)) < 1e-9
    # Every pelvis drifts +x by 1 cm a frame in the velocity channel: the integrated pelvis is f cm
    # off at frame f, the other joints exact -> mean over (F frames, 22 joints), both persons alike.
    delta = 0.01
    biased = x.at[..., rep.VELOCITIES.start].add(delta)  # pelvis x velocity
    terms = loss(rep.normalize(biased, stats))
    hand = sum((f * delta) ** 2 for f in range(frames)) / (frames * 22)
    assert float(terms.integrated) == pytest.approx(hand, rel=1e-3)
    assert float(terms.integrated_distance_map) > 0 and float(terms.velocity) < 1e-9  # positions untouched
    base = diffusion_loss(rep.normalize(biased, stats), target, t, stats)  # InterGen's weights: the term is off
    assert float(terms.total) - float(base.total) == pytest.approx(2.0 * hand, rel=1e-3)
    # A change of the position channel alone leaves the integrated terms at 0.
    moved = loss(rep.normalize(x.at[..., rep.POSITIONS].add(0.05), stats))
    assert abs(float(moved.integrated)) < 1e-9 and float(moved.distance_map) >= 0
    # Frames from 4 on masked: a joint counts only while every frame up to it is real.
    valid = jnp.zeros((2, 1, frames, 262)).at[:, :, :4].set(1.0)
    masked = loss(rep.normalize(biased, stats), valid)
    assert float(masked.integrated) == pytest.approx(sum((f * delta) ** 2 for f in range(4)) / (4 * 22), rel=1e-3)
    # Diffusion steps above t_max: no geometric term, the integrated ones included.
    late = diffusion_loss(rep.normalize(biased, stats), target, jnp.array([800, 900]), stats, LossWeights(integrated=2.0))
    assert float(late.integrated) == 0.0


@variants
def test_continuations_get_their_own_gate_and_distance_map_threshold(variant):
    from mcia.diffusion.losses import LossWeights, diffusion_loss

    x, stats = _loss_batch()
    target = rep.normalize(x, stats)
    wobble = 0.05 * jnp.sin(1.3 * jnp.arange(x.shape[2])[:, None] + jnp.arange(66.0))  # [F, 66] positions
    pred = rep.normalize(x.at[..., rep.POSITIONS].add(wobble), stats)
    t = jnp.array([800, 900])  # above the gate (t_max 700): no geometric term for an unobserved sample
    geometric = ("velocity", "bone_length", "foot_skating", "distance_map", "relative_facing")
    weights = LossWeights(observed_t_max=1000, observed_distance_map_threshold_m=2.5)
    loss = variant(lambda p, tt, obs: diffusion_loss(p, target[:tt.shape[0]], tt, stats, weights, None, obs))
    mixed = loss(pred, t, jnp.array([True, False]))
    # Only the observed sample counts, with the wide threshold: the geometric terms of it alone.
    alone = diffusion_loss(pred[:1], target[:1], t[:1], stats, LossWeights(t_max=1000, distance_map_threshold_m=2.5))
    for name in geometric:
        assert name == "foot_skating" or float(getattr(alone, name)) > 0, name  # no planted feet here
        assert float(getattr(mixed, name)) == pytest.approx(float(getattr(alone, name)), rel=1e-5), name
    # Nothing observed, or the fields unset: InterGen's gate, so no geometric term at these steps.
    for terms in (loss(pred, t, jnp.array([False, False])),
                  diffusion_loss(pred, target, t, stats, LossWeights(), None, jnp.array([True, True]))):
        assert all(float(getattr(terms, name)) == 0.0 for name in geometric)
    # Below the gate the observed sample's wider threshold counts far entries the default skips.
    low = jnp.array([10, 20])
    wide = loss(pred, low, jnp.array([True, True]))
    narrow = diffusion_loss(pred, target, low, stats)
    assert float(wide.distance_map) != pytest.approx(float(narrow.distance_map), rel=1e-3)
    assert float(wide.velocity) == pytest.approx(float(narrow.velocity), rel=1e-6)


def test_loss_weights_are_flags_recorded_in_the_config():
    from mcia.cli import parse_config
    from mcia.diffusion.losses import LossWeights
    from mcia.diffusion.train import TrainConfig

    config = parse_config(TrainConfig, ["--integrated", "10", "--integrated-distance-map", "3"])
    assert config.loss == LossWeights(integrated=10.0, integrated_distance_map=3.0)
    assert train_config_from_meta(dataclasses.asdict(config)).loss == config.loss
    assert train_config_from_meta({}).loss == LossWeights()  # models trained before the field: InterGen's
    with pytest.raises(ValueError, match="LossWeights: weights must be >= 0.*integrated"):
        LossWeights(integrated=-1.0)
