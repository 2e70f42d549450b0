"""Training of the two-character model: a jit-compiled step, checkpoints, resume, NaN guard.

The step is a pure function ``(state, data, key) -> (state, metrics)``; the Python loop around
it only logs, validates and checkpoints. The whole training set lives on the device and batches
are drawn inside the step, so a step is one compiled call.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import json
import math
import time
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mcia import checkpoint
from mcia import representation as rep
from mcia.data.dataset import DatasetConfig
from mcia.diffusion.denoiser import DenoiserApply, DenoiserConfig, InteractionDenoiser, count_params
from mcia.diffusion.distill import TeacherFn, distill_batch
from mcia.diffusion.losses import LossTerms, LossWeights, diffusion_loss
from mcia.diffusion.schedule import Schedule, cosine_schedule, q_sample


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on; mirrored one to one on the command line."""

    out: str = "runs/diffusion"  # run directory (checkpoint, log, model); rerun to resume
    data: DatasetConfig = DatasetConfig()
    # The network's size; its motion types and longest window are set from the data.
    model: DenoiserConfig = dataclasses.field(default=DenoiserConfig(), metadata={
        "omit": ("feature_dim", "max_frames", "num_motion_types")})
    motion_type: str = "salsa"  # name of the data's motion type (the SBU loader's: fighting)
    loss: LossWeights = LossWeights()  # the loss terms' weights (mcia/diffusion/losses.py)
    # optimisation
    steps: int = dataclasses.field(default=20000, metadata={"flag": "train-steps", "aliases": ("steps",)})
    batch_size: int = 32  # windows per step
    lr: float = 1e-4  # AdamW peak learning rate
    warmup_steps: int = 500  # steps of linear learning-rate warm-up
    weight_decay: float = 2e-5  # AdamW weight decay
    grad_clip: float = 0.5  # global gradient-norm clip
    cfg_drop: float = 0.1  # share of samples trained with the null motion type
    # Observed-prefix conditioning (what inpainting needs): this share of samples gets its first
    # prefix_frames frames clean in the network input (3/4 of them for both persons, 1/4 for one
    # person: a virtual partner), as the sampler gives observed frames (SamplerConfig.clean_observed).
    prefix_prob: float = 0.5
    prefix_frames: int = 10  # observed frames of a prefix-conditioned sample
    init_from: str = ""  # a model.msgpack to start from (fine-tuning); "" = random initialisation
    # Sampler distillation (mcia/diffusion/distill.py): a teacher model.msgpack. The run then trains a
    # student sampled at distill_steps DDIM steps to take, at each of them, the step the teacher takes
    # in distill_substeps; it starts from the teacher unless init_from is given. "" = plain training.
    distill_from: str = ""
    distill_steps: int = 4  # DDIM steps the student is sampled at (SamplerConfig.num_steps)
    distill_substeps: int = 5  # teacher DDIM steps per student step
    ema_decay: float = 0.999  # decay of the parameters' moving average (what sampling uses)
    diffusion_steps: int = 1000  # steps of the noise schedule
    # bookkeeping
    log_every: int = 50  # steps between log rows
    val_every: int = 500  # steps between validation losses
    ckpt_every: int = 500  # steps between checkpoints
    # Also keep the model of every this many steps as model_<step>.msgpack beside the latest (a curve
    # against training step: experiments.seam_curve --models RUN/model_*.msgpack); 0 = the latest only.
    keep_every: int = 0
    val_windows: int = 256  # held-out windows of the validation loss
    seed: int = 0  # PRNG seed (initialisation, batches, noise)

    def __post_init__(self):
        if self.distill_steps < 1 or self.distill_substeps < 1:
            raise ValueError(f"TrainConfig: distill_steps and distill_substeps must be >= 1, got "
                             f"{self.distill_steps}, {self.distill_substeps}")
        if self.keep_every < 0:
            raise ValueError(f"TrainConfig: keep_every must be >= 0 steps (0: keep the latest model only), got "
                             f"{self.keep_every}")
        if not 0.0 <= self.prefix_prob <= 1.0:
            raise ValueError(f"TrainConfig: prefix_prob must lie in [0, 1], got {self.prefix_prob}")

    def denoiser_config(self, num_motion_types: int = 1) -> DenoiserConfig:
        """The network's config for data with ``num_motion_types`` motion types."""
        return dataclasses.replace(self.model, max_frames=max(64, self.data.window),
                                   num_motion_types=num_motion_types)


# Fields of the flat training config of earlier releases (shipped models' metadata) -> where they live now.
_FLAT_FIELDS = {"bvh_dir": ("data", "bvh_dir"), "data_dir": ("data", "cache"), "window": ("data", "window"),
                "stride": ("data", "stride"), "classes": ("data", "classes"), "width": ("model", "width"),
                "blocks": ("model", "blocks"), "heads": ("model", "heads"), "ffn": ("model", "ffn"),
                "dropout": ("model", "dropout")}


def train_config_from_meta(values: dict) -> TrainConfig:
    """The :class:`TrainConfig` a model's metadata records (``meta["train_config"]``), in the
    nested layout or the flat one of earlier releases."""
    from mcia.cli import config_from_dict

    nested: dict = {k: v for k, v in values.items() if k not in _FLAT_FIELDS}
    for key, (group, name) in _FLAT_FIELDS.items():
        if key in values:
            nested.setdefault(group, {})[name] = values[key]
    return config_from_dict(TrainConfig, nested)


class TrainState(NamedTuple):
    step: jax.Array
    params: Any
    ema_params: Any
    opt_state: Any
    key: jax.Array


def learning_rate(config: TrainConfig) -> optax.Schedule:
    """Linear warm-up to ``lr``, then cosine decay to 1 % of it at ``steps``."""
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=config.lr,
        warmup_steps=max(1, config.warmup_steps),
        decay_steps=max(config.steps, config.warmup_steps + 1),
        end_value=config.lr * 0.01,
    )


def make_optimizer(config: TrainConfig) -> optax.GradientTransformation:
    """AdamW with warm-up and cosine decay, gradient-norm clipping (docs/METHOD.md §3)."""
    return optax.chain(
        optax.clip_by_global_norm(config.grad_clip),
        optax.adamw(learning_rate(config), weight_decay=config.weight_decay),
    )


def init_state(config: TrainConfig, model: InteractionDenoiser, key: jax.Array) -> TrainState:
    k_init, k_run = jax.random.split(key)
    x = jnp.zeros((1, 2, config.data.window, rep.FEATURE_DIM), jnp.float32)
    params = model.init(k_init, x, jnp.zeros((1,), jnp.int32), jnp.zeros((1,), jnp.int32), deterministic=True)
    opt_state = make_optimizer(config).init(params)
    return TrainState(jnp.zeros((), jnp.int32), params, params, opt_state, k_run)


def make_train_step(
    config: TrainConfig,
    model: InteractionDenoiser,
    schedule: Schedule,
    stats: rep.NormStats,
    motion_type: int = 0,
    null_type: int = 1,
    teacher: tuple[TeacherFn, Any] | None = None,
):
    """Returns a jitted ``step(state, data [N, 2, F, 262] un-normalised, frame_valid [N, F] | None,
    feature_valid [262] | None) -> (state, LossTerms)``. The validity masks (1 = real data) are
    mirror- and swap-invariant by construction (per frame, shared by both persons; per feature,
    the same for left and right), so they survive the augmentation unchanged.

    ``teacher = (apply(params, x, t, motion_type) -> x0, params)`` makes it a distillation step
    (:mod:`mcia.diffusion.distill`): windows are noised to the student's ``config.distill_steps``
    grid and the target is the teacher's ``config.distill_substeps``-step jump instead of the data."""
    tx = make_optimizer(config)

    def loss_fn(params, x_t, t, target, types, dropout_key, mask, observed):
        pred = model.apply(params, x_t, t, types, deterministic=False, rngs={"dropout": dropout_key})
        terms = diffusion_loss(pred, target, t, stats, config.loss, mask, observed)
        return terms.total, terms

    @jax.jit
    def step(state: TrainState, teacher_params, data: jax.Array, frame_valid: jax.Array | None = None,
             feature_valid: jax.Array | None = None):
        key, k_idx, k_aug, k_t, k_noise, k_drop, k_cfg, k_pre = jax.random.split(state.key, 8)
        idx = jax.random.randint(k_idx, (config.batch_size,), 0, data.shape[0])
        mask = loss_mask(None if frame_valid is None else frame_valid[idx], feature_valid)
        raw = data[idx]
        raw = jax.vmap(rep.augment)(jax.random.split(k_aug, config.batch_size), raw)
        x0 = rep.normalize(raw, stats)
        noise = jax.random.normal(k_noise, x0.shape)
        drop = jax.random.uniform(k_cfg, (config.batch_size,)) < config.cfg_drop
        types = jnp.where(drop, null_type, motion_type).astype(jnp.int32)
        given = prefix_mask(k_pre, x0.shape, config)
        if teacher is None:
            t = jax.random.randint(k_t, (config.batch_size,), 0, schedule.betas.shape[0])
            x_t = jnp.where(given > 0, x0, q_sample(schedule, x0, t, noise))  # observed frames enter clean
            target = x0
        else:
            index = jax.random.randint(k_t, (config.batch_size,), 0, config.distill_steps)
            x_t, t, target = distill_batch(functools.partial(teacher[0], teacher_params), schedule, x0, given, index,
                                           noise, types, config.distill_steps, config.distill_substeps)
        observed = jnp.max(given, axis=(1, 2, 3)) > 0  # [B] the samples that continue a clean prefix
        (_, terms), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, x_t, t, target, types, k_drop,
                                                                       mask, observed)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        ema = jax.tree_util.tree_map(
            lambda e, p: config.ema_decay * e + (1.0 - config.ema_decay) * p, state.ema_params, params
        )
        return TrainState(state.step + 1, params, ema, opt_state, key), terms

    teacher_params = None if teacher is None else teacher[1]
    return lambda state, data, frame_valid=None, feature_valid=None: step(state, teacher_params, data, frame_valid,
                                                                          feature_valid)


def prefix_mask(key: jax.Array, shape: tuple, config: TrainConfig) -> jax.Array:
    """``[B, 2, F, 1]`` 1 on the frames a sample gets clean (observed-prefix conditioning):
    with probability ``prefix_prob`` the first ``prefix_frames`` frames, of both persons (3/4)
    or of one random person (1/4); otherwise none."""
    b, _, f, _ = shape
    k_u, k_who = jax.random.split(key)
    u = jax.random.uniform(k_u, (b,))
    both = u < 0.75 * config.prefix_prob
    one = (u >= 0.75 * config.prefix_prob) & (u < config.prefix_prob)
    who = jax.random.bernoulli(k_who, 0.5, (b,))
    person = jnp.stack([both | (one & who), both | (one & ~who)], axis=1)  # [B, 2]
    frames = jnp.arange(f) < config.prefix_frames  # [F]
    return (person[:, :, None] & frames[None, None, :]).astype(jnp.float32)[..., None]


def loss_mask(frame_valid: jax.Array | None, feature_valid: jax.Array | None) -> jax.Array | None:
    """``[B, F]`` frame and ``[262]`` feature validity -> a loss mask ``[B, 1, F, 262]`` (or
    ``[262]``, or None when both are None)."""
    if frame_valid is None and feature_valid is None:
        return None
    fe = jnp.ones((rep.FEATURE_DIM,), jnp.float32) if feature_valid is None else feature_valid
    if frame_valid is None:
        return fe
    return frame_valid[:, None, :, None] * fe[None, None, None, :]


def make_eval_loss(
    config: TrainConfig,
    model: InteractionDenoiser,
    schedule: Schedule,
    stats: rep.NormStats,
    motion_type: int = 0,
    teacher: tuple[TeacherFn, Any] | None = None,
):
    """A deterministic validation loss: fixed windows, fixed steps spread over [0, T), fixed noise.
    With a ``teacher`` (distillation, :func:`make_train_step`): the windows cycle through the
    student's steps, their first ``config.prefix_frames`` frames observed for both persons (how
    scenes use the model), and the target is the teacher's jump."""

    @jax.jit
    def eval_loss(params, teacher_params, data: jax.Array, key: jax.Array, frame_valid: jax.Array | None = None,
                  feature_valid: jax.Array | None = None) -> LossTerms:
        n = data.shape[0]
        x0 = rep.normalize(data, stats)
        noise = jax.random.normal(key, x0.shape)
        types = jnp.full((n,), motion_type, jnp.int32)
        if teacher is None:
            t = (jnp.arange(n) * schedule.betas.shape[0] // n).astype(jnp.int32)
            x_t, target = q_sample(schedule, x0, t, noise), x0
            observed = None  # nothing observed
        else:
            observed = jnp.ones((n,), bool)  # every window continues its prefix
            given = jnp.broadcast_to((jnp.arange(x0.shape[2]) < config.prefix_frames)[None, None, :, None],
                                     (n, 2, x0.shape[2], 1)).astype(jnp.float32)
            x_t, t, target = distill_batch(functools.partial(teacher[0], teacher_params), schedule, x0, given,
                                           jnp.arange(n) % config.distill_steps, noise, types, config.distill_steps,
                                           config.distill_substeps)
        pred = model.apply(params, x_t, t, types, deterministic=True)
        return diffusion_loss(pred, target, t, stats, config.loss, loss_mask(frame_valid, feature_valid), observed)

    teacher_params = None if teacher is None else teacher[1]
    return lambda params, data, key, frame_valid=None, feature_valid=None: eval_loss(
        params, teacher_params, data, key, frame_valid, feature_valid)


CSV_FIELDS = ["step", "loss", "mse", "velocity", "bone_length", "foot_skating", "distance_map",
              "relative_facing", "integrated", "integrated_distance_map", "val_loss", "val_mse", "lr", "seconds"]


def _read_log(path: Path, upto_step: int) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(r["step"]) <= upto_step]
    return rows


def _write_log(path: Path, rows: list[dict]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS)
        w.writeheader()
        w.writerows(rows)


def _plot_log(rows: list[dict], path: Path) -> None:
    """Train and validation loss against the step (log scale)."""
    from mcia import viz

    def column(name):
        return [float(r[name]) if r[name] not in ("", None) else float("nan") for r in rows]

    table = {"step": column("step"), "train loss": column("loss"),
             "validation loss (held-out pairs)": column("val_loss")}
    viz.plot_curves(table, path, "step", ["train loss", "validation loss (held-out pairs)"], logy=True,
                    ylabel="loss")


def _init_from(state: TrainState, path: str, model_config: DenoiserConfig) -> TrainState:
    """Start from a trained ``model.msgpack`` (its EMA parameters become parameters and EMA)."""
    tree, meta = checkpoint.load(path)
    if meta.get("model") != dataclasses.asdict(model_config):
        raise ValueError(f"--init-from {path}: a model of another config {meta.get('model')}, "
                         f"this run's is {dataclasses.asdict(model_config)}")
    from flax import serialization

    try:
        loaded = serialization.from_state_dict(state.params, tree["params"])
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"--init-from {path}: parameters do not fit this model: {e}") from e
    params = jax.tree_util.tree_map(lambda ref, x: jnp.asarray(x, ref.dtype), state.params, loaded)
    print(f"initialised from {path} (trained {meta.get('step')} steps)")
    return state._replace(params=params, ema_params=params)


def _finite(tree) -> bool:
    return bool(all(np.isfinite(np.asarray(x)).all() for x in jax.tree_util.tree_leaves(tree)))


class _Data(NamedTuple):
    """The training and validation arrays on the device (validity masks None = all real)."""

    train: jax.Array  # [N, 2, F, 262] un-normalised
    train_valid: jax.Array | None  # [N, F]
    feature_valid: jax.Array | None  # [262]
    val: jax.Array | None  # [V, 2, F, 262], up to val_windows spread over the held-out set
    val_valid: jax.Array | None  # [V, F]


def _device_data(config: TrainConfig, train_data, val_data, train_valid, val_valid, feature_valid) -> _Data:
    data = jnp.asarray(train_data, jnp.float32)
    data_valid = None if train_valid is None else jnp.asarray(train_valid, jnp.float32)
    fe_valid = None if feature_valid is None else jnp.asarray(feature_valid, jnp.float32)
    if data_valid is not None and data_valid.shape != data.shape[:1] + data.shape[2:3]:
        raise ValueError(f"train_valid must be [windows, frames] = {data.shape[:1] + data.shape[2:3]}, "
                         f"got {data_valid.shape}")
    val = val_v = None
    if len(val_data):
        sel = np.linspace(0, len(val_data) - 1, min(config.val_windows, len(val_data))).astype(int)
        val = jnp.asarray(val_data[sel], jnp.float32)
        val_v = None if val_valid is None else jnp.asarray(np.asarray(val_valid)[sel], jnp.float32)
    return _Data(data, data_valid, fe_valid, val, val_v)


def resume_or_init(config: TrainConfig, model: InteractionDenoiser, out: Path) -> tuple[TrainState, list[dict]]:
    """-> (state, log rows): the checkpoint in ``out`` when there is one (of the same network),
    else a fresh state (from ``init_from`` when given)."""
    model_config = model.config
    state = init_state(config, model, jax.random.PRNGKey(config.seed))
    ckpt_path = out / "checkpoint.msgpack"
    if not ckpt_path.exists():
        init = config.init_from
        if not init and config.distill_from:  # a student starts as its teacher when it has the teacher's size
            teacher_model = checkpoint.load(config.distill_from)[1].get("model")
            init = config.distill_from if teacher_model == dataclasses.asdict(model_config) else ""
        return (_init_from(state, init, model_config) if init else state), []
    state, meta = checkpoint.load(ckpt_path, state)
    if meta.get("model") != dataclasses.asdict(model_config):
        raise ValueError(f"{ckpt_path}: checkpoint is of another model config {meta.get('model')}")
    print(f"resuming from {ckpt_path} at step {int(state.step)}")
    return state, _read_log(out / "log.csv", int(state.step))


def _log_row(step: int, terms: list[LossTerms], lr: float, seconds: float) -> dict:
    """One ``log.csv`` row: the mean of the steps' loss terms since the last row."""
    mean = jax.tree_util.tree_map(lambda *x: float(np.mean(np.asarray(x))), *terms)
    return {"step": step, "loss": mean.total, "mse": mean.mse, "velocity": mean.velocity,
            "bone_length": mean.bone_length, "foot_skating": mean.foot_skating,
            "distance_map": mean.distance_map, "relative_facing": mean.relative_facing,
            "integrated": mean.integrated, "integrated_distance_map": mean.integrated_distance_map,
            "val_loss": "", "val_mse": "", "lr": lr, "seconds": round(seconds, 2)}


def checkpoint_step(out: Path, state: TrainState, rows: list[dict], meta: dict, stats: rep.NormStats) -> None:
    """Write the checkpoint, the log, its plot and ``model.msgpack`` (EMA parameters, what
    sampling loads) for the state at ``meta["step"]``."""
    checkpoint.save(out / "checkpoint.msgpack", state, meta)
    _write_log(out / "log.csv", rows)
    save_model(out / "model.msgpack", state, rows, meta, stats)
    if len(rows) > 1:
        _plot_log(rows, out / "loss.png")


def save_model(path: Path, state: TrainState, rows: list[dict], meta: dict, stats: rep.NormStats) -> None:
    """``model.msgpack``-style file of the state's EMA parameters (what sampling loads), with the
    run's ``meta`` (its ``step`` included) and the last log row's losses."""
    model_meta = dict(meta)
    if rows:
        model_meta["final"] = {k: rows[-1][k] for k in ("loss", "val_loss") if k in rows[-1]}
    tree = {"params": state.ema_params, "stats": {"mean": stats.mean, "std": stats.std}}
    checkpoint.save(path, tree, model_meta)


def load_teacher(config: TrainConfig, stats: rep.NormStats, motion_types: tuple[str, ...]) -> tuple[TeacherFn, Any]:
    """``(apply, params)`` of the model ``config.distill_from``, checked to share this run's
    normalisation statistics and motion types (a student learns in its teacher's feature space)."""
    from mcia.diffusion.pretrained import load_model

    teacher = load_model(config.distill_from)
    if teacher.motion_types != tuple(motion_types):
        raise ValueError(f"--distill-from {config.distill_from}: the teacher's motion types {teacher.motion_types} "
                         f"are not this run's {tuple(motion_types)}")
    for name, ours, theirs in zip(("mean", "std"), stats, teacher.stats):
        worst = float(np.max(np.abs(np.asarray(ours) - np.asarray(theirs)) / (np.abs(np.asarray(theirs)) + 1e-6)))
        if worst > 1e-4:
            raise ValueError(f"--distill-from {config.distill_from}: the teacher was trained on other data (its "
                             f"normalisation {name} differs from this dataset's by up to {worst:.2g} relative); "
                             f"give the teacher's --data")
    return DenoiserApply(teacher.config), teacher.params


def _compiled_steps(config: TrainConfig, model: InteractionDenoiser, stats: rep.NormStats,
                    motion_types: tuple[str, ...]):
    """-> (train step, validation loss) for the run's motion type (the null type is the last row);
    distillation steps when ``config.distill_from`` names a teacher."""
    schedule = cosine_schedule(config.diffusion_steps)
    motion_index = motion_types.index(config.motion_type)
    teacher = load_teacher(config, stats, motion_types) if config.distill_from else None
    return (make_train_step(config, model, schedule, stats, motion_index, len(motion_types), teacher),
            make_eval_loss(config, model, schedule, stats, motion_index, teacher))


def _validation(eval_fn, state: TrainState, data: _Data) -> dict:
    """Validation loss and MSE of the EMA parameters at fixed noise (the same key every time)."""
    terms = eval_fn(state.ema_params, data.val, jax.random.PRNGKey(12345), data.val_valid, data.feature_valid)
    return {"val_loss": float(terms.total), "val_mse": float(terms.mse)}


def _nan_stop(step: int, config: TrainConfig, loss: float, saved_step: int | None, out: Path) -> FloatingPointError:
    where = (f"stopped, the last good checkpoint at step {saved_step} is kept in {out / 'checkpoint.msgpack'}"
             if saved_step is not None else "stopped before any checkpoint was written")
    return FloatingPointError(f"loss became {loss} between steps {step - config.log_every} and {step}; {where}")


def train(config: TrainConfig, train_data: np.ndarray, val_data: np.ndarray, stats: rep.NormStats,
          motion_types: tuple[str, ...] = ("salsa",), extra_meta: dict | None = None, progress: bool = True,
          train_valid: np.ndarray | None = None,
          val_valid: np.ndarray | None = None, feature_valid: np.ndarray | None = None) -> dict:
    """Train (or resume) in ``config.out``; returns the final record.

    ``train_valid [N, F]`` / ``val_valid [M, F]`` (frames) and ``feature_valid [262]`` are the
    dataset's validity masks (``MotionDataset``); None means everything is real data. Files in
    ``config.out``: see :func:`checkpoint_step`.
    """
    from tqdm import tqdm

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    if config.motion_type not in motion_types:
        raise ValueError(f"motion type {config.motion_type!r} not in {motion_types}")
    model = InteractionDenoiser(config.denoiser_config(len(motion_types)))
    stats = rep.NormStats(jnp.asarray(stats.mean, jnp.float32), jnp.asarray(stats.std, jnp.float32))
    state, rows = resume_or_init(config, model, out)
    step_fn, eval_fn = _compiled_steps(config, model, stats, motion_types)
    data = _device_data(config, train_data, val_data, train_valid, val_valid, feature_valid)
    meta = {"model": dataclasses.asdict(model.config), "train_config": dataclasses.asdict(config),
            "motion_types": list(motion_types), **(extra_meta or {})}
    start = int(state.step)
    t0 = time.time() - (float(rows[-1]["seconds"]) if rows else 0.0)
    saved_step = start if (out / "checkpoint.msgpack").exists() else None
    bar = tqdm(total=config.steps, initial=start, disable=not progress, desc="train", dynamic_ncols=True)
    acc: list[LossTerms] = []
    lr_schedule = learning_rate(config)
    compile_t = time.time()
    for s in range(start, config.steps):
        state, terms = step_fn(state, data.train, data.train_valid, data.feature_valid)
        if s == start:
            jax.block_until_ready(terms.total)
            bar.write(f"compiled train step in {time.time() - compile_t:.1f}s "
                      f"({count_params(state.params) / 1e6:.2f}M parameters)")
        acc.append(terms)
        step = s + 1
        if step % config.log_every == 0 or step == config.steps:
            row, acc = _log_row(step, acc, float(lr_schedule(step)), time.time() - t0), []
            if not math.isfinite(row["loss"]) or not _finite(state.params):
                bar.close()
                raise _nan_stop(step, config, row["loss"], saved_step, out)
            if data.val is not None and (step % config.val_every == 0 or step == config.steps):
                row.update(_validation(eval_fn, state, data))
            rows.append(row)
            bar.set_postfix(loss=f"{row['loss']:.4f}", val=row["val_loss"] and f"{row['val_loss']:.4f}")
        bar.update(1)
        if (step % config.ckpt_every == 0 or step == config.steps) and _finite(state.params):
            checkpoint_step(out, state, rows, {"step": step, **meta}, stats)
            saved_step = step
        if config.keep_every and step % config.keep_every == 0 and _finite(state.params):
            save_model(out / f"model_{step:06d}.msgpack", state, rows, {"step": step, **meta}, stats)
    bar.close()
    return _record(out, state, rows)


def _record(out: Path, state: TrainState, rows: list[dict]) -> dict:
    """The run's final record (also written as ``record.json``)."""
    record = {"steps": int(state.step), "parameters": count_params(state.params)}
    if rows:
        record["final_loss"] = rows[-1]["loss"]
        vals = [r for r in rows if r["val_loss"] != ""]
        if vals:
            record["final_val_loss"] = vals[-1]["val_loss"]
    (out / "record.json").write_text(json.dumps(record, indent=2))
    return record
