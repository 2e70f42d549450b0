"""Sampler distillation: the one-step target inverts DDIM, a 1-substep jump is the teacher's own
step, the student grid is the sampler's, and a distillation run trains, resumes and checks its teacher."""

import csv
import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcia import checkpoint
from mcia import representation as rep
from mcia.diffusion import distill
from mcia.diffusion.denoiser import DenoiserApply, DenoiserConfig
from mcia.diffusion.sampler import SamplerConfig, inpaint
from mcia.diffusion.schedule import cosine_schedule, ddim_step, ddim_timesteps
from mcia.diffusion.train import train
from denoiser_helpers import random_denoiser_params
from test_train import _synthetic_windows, _tiny

SCHEDULE = cosine_schedule(1000)


@pytest.mark.parametrize("t, t_next", [(999, 666), (666, 333), (333, 0), (0, -1), (500, 499)])
def test_one_step_target_inverts_ddim(t, t_next):
    k1, k2 = jax.random.split(jax.random.PRNGKey(t))
    x0 = jax.random.normal(k1, (3, 2, 5, 7))
    z_t = jax.random.normal(k2, x0.shape)
    tt, tn = jnp.full((3,), t), jnp.full((3,), t_next)
    z_next = ddim_step(SCHEDULE, z_t, x0, tt, tn)
    back = jax.jit(distill.one_step_target)(SCHEDULE, z_t, z_next, tt, tn)
    np.testing.assert_allclose(np.asarray(back), np.asarray(x0), atol=2e-4)


def test_student_grid_is_the_samplers_and_substeps_span_it():
    t, t_next = distill.student_grid(1000, 4)
    np.testing.assert_array_equal(t, ddim_timesteps(1000, 4))
    np.testing.assert_array_equal(t_next, [666, 333, 0, -1])
    sub = np.asarray(distill.teacher_substeps(jnp.asarray(t), jnp.asarray(t_next), 3))
    chex.assert_shape(sub, (4, 4))
    np.testing.assert_array_equal(sub[:, 0], t)
    np.testing.assert_array_equal(sub[:, -1], t_next)
    np.testing.assert_array_equal(sub[0], [999, 888, 777, 666])
    np.testing.assert_array_equal(sub[3], [0, 0, 0, -1])  # repeats at 0 are steps that change nothing
    assert np.all(np.diff(sub, axis=1) <= 0)
    with pytest.raises(ValueError, match="substeps must be >= 1"):
        distill.teacher_substeps(jnp.asarray(t), jnp.asarray(t_next), 0)


def _teacher(frames=6):
    config = DenoiserConfig(width=16, blocks=1, heads=2, ffn=32, dropout=0.0, max_frames=16, num_motion_types=1)
    return DenoiserApply(config), random_denoiser_params(config, frames)


def test_a_repeated_timestep_changes_nothing():
    z = jax.random.normal(jax.random.PRNGKey(0), (2, 2, 6, rep.FEATURE_DIM))
    x0 = jax.random.normal(jax.random.PRNGKey(1), z.shape)
    t = jnp.zeros((2,), jnp.int32)
    np.testing.assert_allclose(np.asarray(ddim_step(SCHEDULE, z, x0, t, t)), np.asarray(z), atol=1e-5)


@pytest.mark.parametrize("index", [0, 2, 3])
def test_one_substep_target_is_the_teachers_own_x0(index):
    """With one teacher step per student step the target is the teacher's inpainted x0: a student
    equal to its teacher already matches it (on every entry the sampler keeps)."""
    apply, params = _teacher()
    teacher_fn = lambda x, t, m: apply(params, x, t, m)  # noqa: E731
    k1, k2 = jax.random.split(jax.random.PRNGKey(index))
    x0 = jax.random.normal(k1, (2, 2, 6, rep.FEATURE_DIM))
    noise = jax.random.normal(k2, x0.shape)
    given = jnp.zeros((2, 2, 6, 1)).at[:, :, :2].set(1.0).at[1, 1].set(0.0)  # window 1: a virtual partner
    idx = jnp.full((2,), index, jnp.int32)
    types = jnp.zeros((2,), jnp.int32)
    x_in, t, target = jax.jit(distill.distill_batch, static_argnums=(0, 7, 8))(
        teacher_fn, SCHEDULE, x0, given, idx, noise, types, 4, 1)
    grid_t, _ = distill.student_grid(1000, 4)
    np.testing.assert_array_equal(np.asarray(t), grid_t[index])
    # the network input: noised where unobserved, clean where observed
    noised = SCHEDULE.sqrt_alphas_cumprod[t][:, None, None, None] * x0 + \
        SCHEDULE.sqrt_one_minus_alphas_cumprod[t][:, None, None, None] * noise
    np.testing.assert_allclose(np.asarray(x_in), np.asarray(inpaint(noised, x0, given)), atol=1e-6)
    own = inpaint(teacher_fn(x_in, t, types), x0, given)
    np.testing.assert_allclose(np.asarray(target), np.asarray(own), atol=5e-3 if index == 0 else 2e-4)
    np.testing.assert_array_equal(np.asarray(jnp.where(given > 0, target, 0.0)), np.asarray(jnp.where(given > 0, x0, 0.0)))


def _teacher_file(tmp_path, data, stats):
    """A tiny trained teacher (``model.msgpack``) for the windows ``data``."""
    cfg = _tiny(tmp_path, out=str(tmp_path / "teacher"), steps=2)
    train(cfg, data, data[:0], stats, progress=False)
    return cfg, tmp_path / "teacher" / "model.msgpack"


def test_distillation_run_trains_resumes_and_starts_from_its_teacher(tmp_path):
    data = _synthetic_windows(6)
    stats = rep.compute_norm_stats(data)
    teacher_cfg, teacher_path = _teacher_file(tmp_path, data, stats)
    cfg = dataclasses.replace(teacher_cfg, out=str(tmp_path / "student"), distill_from=str(teacher_path),
                              distill_steps=3, distill_substeps=2, steps=40, log_every=10, val_every=10,
                              ckpt_every=20, lr=3e-3, prefix_frames=2, prefix_prob=0.9, ema_decay=0.5)
    train(dataclasses.replace(cfg, steps=20), data[:4], data[:4], stats, progress=False)
    record = train(cfg, data[:4], data[:4], stats, progress=False)  # resumed
    assert record["steps"] == 40
    with open(tmp_path / "student" / "log.csv") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [10, 20, 30, 40]
    val = [float(r["val_loss"]) for r in rows]  # the same windows, noise and steps every time
    assert val[-1] < 0.9 * val[0], val
    _, meta = checkpoint.load(tmp_path / "student" / "model.msgpack")
    assert meta["train_config"]["distill_from"] == str(teacher_path)
    assert meta["train_config"]["distill_steps"] == 3


def test_a_teacher_of_other_data_is_refused(tmp_path):
    data = _synthetic_windows(6)
    stats = rep.compute_norm_stats(data)
    teacher_cfg, teacher_path = _teacher_file(tmp_path, data, stats)
    other = rep.NormStats(stats.mean + 0.5, stats.std)
    cfg = dataclasses.replace(teacher_cfg, out=str(tmp_path / "student"), distill_from=str(teacher_path), steps=2)
    with pytest.raises(ValueError, match="teacher was trained on other data"):
        train(cfg, data[:4], data[4:], other, progress=False)
    with pytest.raises(ValueError, match="motion types"):
        train(dataclasses.replace(cfg, motion_type="fighting"), data[:4], data[4:], stats, motion_types=("fighting",),
              progress=False)


def test_bad_distillation_settings_are_named():
    with pytest.raises(ValueError, match="distill_steps"):
        _tiny_config(distill_steps=0)
    with pytest.raises(ValueError, match="prefix_prob"):
        _tiny_config(prefix_prob=1.5)


def _tiny_config(**kw):
    from mcia.diffusion.train import TrainConfig

    return TrainConfig(**kw)


def test_a_student_sampled_off_its_grid_is_warned(capsys):
    from mcia.diffusion import pretrained

    config = DenoiserConfig(width=16, blocks=1, heads=2, ffn=32, dropout=0.0, max_frames=16, num_motion_types=1)
    params = random_denoiser_params(config, 6)
    stats = rep.NormStats(jnp.zeros(rep.FEATURE_DIM), jnp.ones(rep.FEATURE_DIM))
    student = pretrained.make_model(config, params, stats, ("salsa",),
                                    {"train_config": {"distill_from": "teacher.msgpack", "distill_steps": 4}})
    plain = pretrained.make_model(config, params, stats, ("salsa",), {"train_config": {"distill_from": ""}})
    assert pretrained.distilled_steps(student) == 4 and pretrained.distilled_steps(plain) is None
    four, twenty = SamplerConfig(num_steps=4, solver="ddim"), SamplerConfig(num_steps=20, solver="ddim")
    four_trailing = SamplerConfig(num_steps=4, timestep_spacing="trailing", solver="ddim")
    four_2m = SamplerConfig(num_steps=4, solver="dpmpp_2m")
    assert not pretrained.warn_step_mismatch(student, four) and not pretrained.warn_step_mismatch(plain, twenty)
    assert pretrained.warn_step_mismatch(student, twenty, "s.msgpack")
    assert pretrained.warn_step_mismatch(student, four_trailing, "s.msgpack")  # the right count on another grid
    assert not pretrained.warn_step_mismatch(plain, four_trailing, "m.msgpack")  # a plain model takes any grid
    assert pretrained.warn_step_mismatch(student, four_2m, "s.msgpack")  # the right grid, another update
    assert not pretrained.warn_step_mismatch(plain, four_2m, "m.msgpack")
    out = capsys.readouterr().out
    assert "distilled for 4 linspace DDIM steps, sampled here at 20 linspace ddim" in out
    assert "sampled here at 4 trailing ddim" in out
    assert "sampled here at 4 linspace dpmpp_2m (--ddim-steps 4 --ddim-spacing linspace --ddim-solver ddim" in out
    # A scene space: its clips and its first clip (first_clip_steps) are checked each.
    from mcia.interaction.space import SpaceConfig, warn_student_grid

    assert not warn_student_grid(student, SpaceConfig(sampler=four, first_clip_steps=0))
    assert not warn_student_grid(plain, SpaceConfig())
    assert warn_student_grid(student, SpaceConfig(sampler=four, first_clip_steps=20), "s.msgpack")
    out = capsys.readouterr().out
    assert "a scene's first clip sampled here at 20 linspace ddim (--first-clip-steps 4 is" in out
    assert "its clips sampled" not in out
    # The default solver, "auto", samples a student with the DDIM update it learned: no warning.
    assert pretrained.recommended_solver(student) == "ddim" and pretrained.recommended_solver(plain) is None
    assert not pretrained.warn_step_mismatch(student, SamplerConfig(num_steps=4))
    assert capsys.readouterr().out == ""


def test_versus_paper_header_names_a_student_and_its_teacher():
    from experiments.evaluate import versus_paper_markdown
    from mcia.interaction.space import SpaceConfig

    entry = {"method": "InterGen†", "characters": 16, "statistic": "FID_g", "difference": 4.5, "ci95": (4.0, 5.0),
             "verdict": "worse"}
    both = versus_paper_markdown([entry], SpaceConfig(), "runs/student/model.msgpack", "assets/salsa/model.msgpack")
    assert "model `student/model.msgpack` against `salsa/model.msgpack`" in both[1]
    assert "| InterGen† | 16 | FID_g | +4.5 | [+4, +5] | worse |" in both
    assert "against `" not in versus_paper_markdown([entry], SpaceConfig(), "runs/student/model.msgpack", "")[1]


def test_a_distillations_validation_counts_every_window_as_a_continuation(tmp_path):
    """A distillation's validation windows all continue a clean prefix, so the continuations' own
    gate (``LossWeights.observed_t_max``, ``observed_distance_map_threshold_m``) applies to every
    one of them: the loss equals the one with InterGen's gate set to the same values, and differs
    from the loss under InterGen's gate alone (the student's grid has steps above its t_max = 700)."""
    from mcia.diffusion.denoiser import InteractionDenoiser
    from mcia.diffusion.losses import LossWeights
    from mcia.diffusion.train import make_eval_loss

    data = _synthetic_windows(4)
    stats = rep.compute_norm_stats(data)
    apply, params = _teacher(frames=8)
    student = InteractionDenoiser(apply.config)
    student_params = jax.tree_util.tree_map(lambda p: p * 1.1, params)  # not the teacher: nonzero terms

    def val(loss):
        cfg = dataclasses.replace(_tiny(tmp_path), loss=loss, prefix_frames=3, distill_steps=4,
                                  distill_substeps=1)
        fn = make_eval_loss(cfg, student, SCHEDULE, stats, 0, (apply, params))
        return np.asarray(fn(student_params, jnp.asarray(data), jax.random.PRNGKey(0)))

    gated = val(LossWeights(observed_t_max=1000, observed_distance_map_threshold_m=2.5))
    every = val(LossWeights(t_max=1000, distance_map_threshold_m=2.5))
    plain = val(LossWeights())
    np.testing.assert_allclose(gated, every, rtol=1e-6)
    assert not np.allclose(gated, plain, rtol=1e-4), (gated, plain)
