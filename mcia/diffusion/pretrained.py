"""A trained two-character model as one value: config, parameters, normalisation, motion types.

``load_model(path)`` reads a ``model.msgpack`` written by :func:`mcia.diffusion.train.train`
(tree ``{"params": <flax variables>, "stats": {"mean", "std"}}``, JSON meta with ``"model"``
(the :class:`DenoiserConfig` as a dict) and ``"motion_types"``). ``save_model_file`` writes the
shipped form: parameters in float16 (half the size; the sampler's outputs move by ~1e-3 of a
std), statistics in float32. Parameters always come back as float32.

A :class:`TwoCharacterModel` is a pytree whose leaves are the parameters and statistics; the
config, motion types and meta are static, so the model can be an argument of a jitted function.
"""

from __future__ import annotations

import dataclasses
import json
from functools import partial
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mcia import checkpoint
from mcia import representation as rep
from mcia.diffusion.denoiser import DenoiserApply, DenoiserConfig, InteractionDenoiser
from mcia.diffusion.net import Net, make_net
from mcia.diffusion.sampler import DenoiseFn, SamplerConfig, make_denoise_fn, sample

# The built-in model (CMU salsa duets), shipped as package data.
DEFAULT_MODEL_PATH = Path(__file__).resolve().parents[1] / "assets" / "salsa" / "model.msgpack"

TRAIN_COMMAND = "python -m experiments.train_diffusion"


@dataclasses.dataclass(frozen=True)
class TwoCharacterModel:
    """A trained denoiser with everything needed to sample and de-normalise.

    params: flax variables ``{"params": ...}`` of :class:`InteractionDenoiser` (float32);
    stats: per-feature ``NormStats`` ``mean [262]``, ``std [262]`` of the training split;
    motion_types: names of the motion-type embedding rows (index = row; the null type is
    ``config.null_motion_type``); meta_json: the checkpoint's meta as JSON (static and hashable).
    """

    config: DenoiserConfig
    params: Any
    stats: rep.NormStats
    motion_types: tuple[str, ...]
    meta_json: str = "{}"

    @property
    def meta(self) -> dict:
        """The checkpoint's meta (training config, data digest, step, ...), a fresh dict."""
        return json.loads(self.meta_json)

    @property
    def null_motion_type(self) -> int:
        return self.config.null_motion_type

    @property
    def module(self) -> InteractionDenoiser:
        return InteractionDenoiser(self.config)

    def net(self, motion_type: str | None = None) -> Net:
        """The model as a :class:`~mcia.diffusion.net.Net` generating ``motion_type`` (default:
        the model's first)."""
        index = 0 if motion_type is None else motion_type_index(self, motion_type)
        return make_net(DenoiserApply(self.config), self.params, self.stats, index, self.null_motion_type)


jax.tree_util.register_dataclass(
    TwoCharacterModel, data_fields=["params", "stats"], meta_fields=["config", "motion_types", "meta_json"]
)


def make_model(
    config: DenoiserConfig, params, stats: rep.NormStats, motion_types, meta: dict | None = None
) -> TwoCharacterModel:
    """Bundle parts into a :class:`TwoCharacterModel`, checking they fit together."""
    motion_types = tuple(str(m) for m in motion_types)
    if len(motion_types) != config.num_motion_types:
        raise ValueError(
            f"make_model: {len(motion_types)} motion types {motion_types} for a model with "
            f"num_motion_types={config.num_motion_types}"
        )
    stats = rep.NormStats(jnp.asarray(stats.mean, jnp.float32), jnp.asarray(stats.std, jnp.float32))
    for name, value in zip(("mean", "std"), stats):
        if value.shape != (config.feature_dim,):
            raise ValueError(f"make_model: stats.{name} must be [{config.feature_dim}], got {value.shape}")
    _check_params(config, params, "make_model")
    return TwoCharacterModel(config, params, stats, motion_types, json.dumps(meta or {}, sort_keys=True))


def _check_params(config: DenoiserConfig, params, where: str) -> None:
    """Same tree and shapes as a freshly initialised denoiser of ``config``, or ValueError."""
    expected = jax.eval_shape(
        lambda: InteractionDenoiser(config).init(
            jax.random.PRNGKey(0),
            jnp.zeros((1, 2, min(8, config.max_frames), config.feature_dim)),
            jnp.zeros((1,), jnp.int32),
            jnp.zeros((1,), jnp.int32),
        )
    )
    flat_expected = {jax.tree_util.keystr(k): v.shape for k, v in jax.tree_util.tree_leaves_with_path(expected)}
    try:
        flat_given = {jax.tree_util.keystr(k): np.shape(v) for k, v in jax.tree_util.tree_leaves_with_path(params)}
    except Exception as e:  # noqa: BLE001  anything that is not a pytree of arrays
        raise ValueError(f"{where}: parameters are not a pytree of arrays ({e})") from e
    missing = sorted(set(flat_expected) - set(flat_given))
    extra = sorted(set(flat_given) - set(flat_expected))
    if missing or extra:
        raise ValueError(
            f"{where}: parameter tree does not match the denoiser config (missing {missing[:3]}"
            f"{'...' if len(missing) > 3 else ''}, unexpected {extra[:3]}{'...' if len(extra) > 3 else ''})"
        )
    for name, shape in flat_expected.items():
        if tuple(flat_given[name]) != tuple(shape):
            raise ValueError(f"{where}: parameter {name} has shape {flat_given[name]}, the config needs {shape}")


def _config_from_meta(meta: dict, path: Path) -> DenoiserConfig:
    model = meta.get("model")
    if not isinstance(model, dict):
        raise ValueError(f"{path}: meta has no 'model' (denoiser config); not a model file written by train()")
    known = {f.name for f in dataclasses.fields(DenoiserConfig)}
    unknown = sorted(set(model) - known)
    if unknown:
        raise ValueError(f"{path}: model config has fields this mcia does not know: {unknown}")
    try:
        return DenoiserConfig(**model)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{path}: bad model config {model}: {e}") from e


def load_model(path: str | Path) -> TwoCharacterModel:
    """Read a ``model.msgpack`` (float32 or float16 parameters) -> float32 :class:`TwoCharacterModel`."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: no model file there; train one with `{TRAIN_COMMAND} --out runs/diffusion` "
            f"and pass runs/diffusion/model.msgpack"
        )
    tree, meta = checkpoint.load(path)
    if not isinstance(tree, dict) or "params" not in tree or "stats" not in tree:
        raise ValueError(f"{path}: expected a tree with 'params' and 'stats', got {sorted(tree) if isinstance(tree, dict) else type(tree)}")
    config = _config_from_meta(meta, path)
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(np.asarray(a, np.float32)), tree["params"])
    stats_tree = tree["stats"]
    if not isinstance(stats_tree, dict) or set(stats_tree) != {"mean", "std"}:
        raise ValueError(f"{path}: 'stats' must hold 'mean' and 'std'")
    stats = rep.NormStats(np.asarray(stats_tree["mean"], np.float32), np.asarray(stats_tree["std"], np.float32))
    motion_types = meta.get("motion_types")
    if not motion_types:
        raise ValueError(f"{path}: meta has no 'motion_types'")
    for leaf in jax.tree_util.tree_leaves((params, stats)):
        if not np.all(np.isfinite(np.asarray(leaf))):
            raise ValueError(f"{path}: parameters or statistics hold NaN or inf")
    try:
        return make_model(config, params, stats, motion_types, meta)
    except ValueError as e:
        raise ValueError(f"{path}: {e}") from e


def distilled_steps(model: TwoCharacterModel) -> int | None:
    """The DDIM step count a distilled student was trained for (``--distill-steps`` in its training
    config), or None for a model trained on the data (any step count)."""
    train_config = model.meta.get("train_config") or {}
    return int(train_config["distill_steps"]) if train_config.get("distill_from") else None


def recommended_solver(model: TwoCharacterModel) -> str | None:
    """The solver ``model``'s file recommends (``meta["sampler"]["solver"]``, written by
    ``experiments.ship_model --solver``); "ddim" for a distilled student (it learned DDIM's
    jumps); else None."""
    recorded = (model.meta.get("sampler") or {}).get("solver")
    return recorded or ("ddim" if distilled_steps(model) is not None else None)


def resolve_sampler(model: TwoCharacterModel, sampler: SamplerConfig) -> SamplerConfig:
    """``sampler`` with a concrete solver for ``model``: "auto" becomes the model's recommended
    solver (:func:`recommended_solver`), else DPM-Solver++(2M); an explicit solver stays."""
    return sampler.resolved(recommended_solver(model))


def warn_step_mismatch(model: TwoCharacterModel, sampler: SamplerConfig, where: str | Path = "model",
                       what: str = "sampled", hint: str = "") -> bool:
    """Print a warning (and return True) when a distilled student is sampled on another grid than
    it was distilled for (another ``sampler.num_steps``, a ``timestep_spacing`` other than the
    "linspace" grid of ``distill.student_grid``, or a ``solver`` other than the DDIM update it was
    distilled through): each of its steps jumps the teacher's several, so its grid is fixed.
    ``what`` names the use ("sampled", "a scene's first clip sampled"); ``hint`` the flags that
    would match (default: ``--ddim-steps S --ddim-spacing linspace --ddim-solver ddim``)."""
    steps = distilled_steps(model)
    sampler = resolve_sampler(model, sampler)  # "auto" samples a student with DDIM
    if steps is None or (steps == sampler.num_steps and sampler.timestep_spacing == "linspace"
                         and sampler.solver == "ddim"):
        return False
    hint = hint or f"--ddim-steps {steps} --ddim-spacing linspace --ddim-solver ddim"
    print(f"warning: {where} is a student distilled for {steps} linspace DDIM steps, {what} here at "
          f"{sampler.num_steps} {sampler.timestep_spacing} {sampler.solver} ({hint} is what it was trained for)",
          flush=True)
    return True


def load_default() -> TwoCharacterModel:
    """The built-in model (``DEFAULT_MODEL_PATH``)."""
    return load_model(DEFAULT_MODEL_PATH)


def save_model_file(path: str | Path, model: TwoCharacterModel, meta: dict | None = None) -> Path:
    """Write ``model`` with float16 parameters (the shipped form); ``meta`` is merged into the model's.

    Raises ValueError when a parameter does not fit float16 (|value| > 65504).
    """
    params16 = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float32).astype(np.float16), model.params)
    for (keypath, a) in jax.tree_util.tree_leaves_with_path(params16):
        if not np.all(np.isfinite(a)):
            raise ValueError(f"save_model_file: parameter {jax.tree_util.keystr(keypath)} overflows float16")
    full_meta = {
        **model.meta,
        **(meta or {}),
        "model": dataclasses.asdict(model.config),
        "motion_types": list(model.motion_types),
        "params_dtype": "float16",
    }
    tree = {
        "params": params16,
        "stats": {"mean": np.asarray(model.stats.mean, np.float32), "std": np.asarray(model.stats.std, np.float32)},
    }
    return checkpoint.save(path, tree, full_meta)


def denoise_fn(model: TwoCharacterModel) -> DenoiseFn:
    """``(x [B, 2, F, 262], t [B], motion_type [B]) -> x0 [B, 2, F, 262]`` for ``sampler.sample``."""
    return make_denoise_fn(model.module, model.params)


@partial(jax.jit, static_argnames=("config", "guidance_fn"))
def sample_batch(
    model: TwoCharacterModel,
    keys: jax.Array,
    observed: jax.Array,
    mask: jax.Array,
    motion_type: jax.Array,
    config: SamplerConfig = SamplerConfig(),
    guidance_fn=None,
) -> jax.Array:
    """Many windows in one compiled call: ``sampler.sample`` vmapped over the leading axis.

    keys ``[N]`` (``jax.random.split``); observed ``[N, 2, F, 262]`` normalised; mask ``[N, 2, F, 262]``
    or ``[N, 2, F, 1]``; motion_type ``[N]`` int (or a scalar for all). Returns normalised x0
    ``[N, 2, F, 262]``. Compiles once per (shape, config, guidance_fn).
    """
    fn = denoise_fn(model)
    types = jnp.broadcast_to(jnp.asarray(motion_type, jnp.int32), keys.shape[:1])

    def one(key, obs, m, c):
        return sample(fn, key, obs, m, config, c, guidance_fn=guidance_fn, null_motion_type=model.null_motion_type,
                      stats=model.stats)

    return jax.vmap(one)(keys, observed, mask, types)


def motion_type_index(model: TwoCharacterModel, name: str) -> int:
    """Row of the motion-type embedding for ``name``, e.g. ``"salsa"``."""
    if name not in model.motion_types:
        raise ValueError(f"motion type {name!r} unknown to this model; it knows {list(model.motion_types)}")
    return model.motion_types.index(name)


__all__ = [
    "DEFAULT_MODEL_PATH",
    "TwoCharacterModel",
    "denoise_fn",
    "load_default",
    "load_model",
    "make_model",
    "motion_type_index",
    "sample_batch",
    "save_model_file",
]
