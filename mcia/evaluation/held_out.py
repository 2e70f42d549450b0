"""A model's held-out windows and the window metrics its samples are scored by.

Shared by the sample-quality and seam-curve experiments: the held-out test windows of the
split a model was trained on (from its metadata), the two dancers' median skeletons, and the
pooled per-window scores (foot skating, bone-length error, penetration, partner hip distance,
mean jerk; definitions in :mod:`mcia.evaluation.motion_metrics`).
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from mcia.data.dataset import prepare
from mcia.diffusion.train import train_config_from_meta
from mcia.evaluation import motion_metrics as mm


def partner_drift(hip: jax.Array, start: int = 0) -> jax.Array:
    """Mean change of per-frame partner hip distances ``hip [N, F]`` from frame ``start - 1`` (the
    last observed one; 0 when ``start`` is 0) to the last frame -> scalar (m)."""
    return jnp.mean(hip[:, -1] - hip[:, max(start - 1, 0)])


@partial(jax.jit, static_argnames="start")
def window_metrics(positions: jax.Array, references: jax.Array, start: int = 0) -> dict:
    """Scores of windows ``[N, 2, F, 22, 3]`` on frames ``start:`` (jerk and skating also see the
    3 and 1 frames before ``start``). references ``[K, 21]``: candidate skeletons.

    Returns pooled scalars (``foot_skating`` pooled over all contacts; ``partner_drift_m``, the
    mean change of the partner hip distance from frame ``start - 1``, the last observed one, or
    0 to the last frame) and per-frame hip distances ``[N, F - start]``.
    """
    frames = positions.shape[2]
    hip_all = mm.partner_hip_distance(positions)  # [N, F]
    hip = hip_all[:, start:]  # [N, F']
    slide, contact = mm.foot_slides(positions[:, :, max(start - 1, 0):])
    errors = jnp.stack([mm.bone_length_error(positions[:, :, start:], r) for r in references])  # [K, N, 2]
    jerk = mm.mean_jerk(positions[:, :, max(min(start - 3, frames - 4), 0):])  # [N, 2]
    return {
        "foot_skating": jnp.sum(slide * contact) / jnp.maximum(jnp.sum(contact), 1.0),
        "foot_contact_share": jnp.mean(contact),
        "bone_length_error_m": jnp.mean(jnp.min(errors, axis=0)),
        "penetration_share": jnp.mean(hip < mm.PENETRATION_THRESHOLD_M),
        "median_partner_hip_distance_m": jnp.median(hip),
        "mean_jerk": jnp.mean(jerk),
        "partner_drift_m": partner_drift(hip_all, start),
        "hip_distance": hip,
    }


def median_skeletons(positions: np.ndarray) -> np.ndarray:
    """The two dancers' median bone lengths over held-out windows: ``[N, 2, F, 22, 3] -> [2, 21]``."""
    lengths = np.asarray(mm.bone_lengths(jnp.asarray(positions)))  # [N, 2, F, 21]
    return np.median(lengths.transpose(1, 0, 2, 3).reshape(2, -1, lengths.shape[-1]), axis=1)


def model_dataset(meta: dict, data: str = "", cache: str = "data"):
    """The :class:`~mcia.data.dataset.DatasetConfig` of a model's own split (from its metadata:
    window, stride, classes, held-out pairs or sets), its source replaced by ``data`` when given
    and its cache by ``cache``."""
    config = train_config_from_meta(meta.get("train_config", {})).data
    return dataclasses.replace(config, bvh_dir=data or config.bvh_dir, cache=cache,
                               test_trials=tuple(meta.get("data", {}).get("test_pairs", ())))


def held_out_windows(meta: dict, data: str = "", cache: str = "data") -> tuple[np.ndarray, dict]:
    """The complete held-out test windows ``[M, 2, W, 262]`` of a model's own split (its data
    directory unless ``data`` names another, window, stride, classes, held-out pairs or sets),
    from the dataset cache ``cache``; windows padded past a short sequence's end are left out.
    Returns the windows and a summary (cache file, data directory, held-out pairs, count)."""
    config = model_dataset(meta, data, cache)
    test_pairs = config.test_trials
    dataset, path, _ = prepare(config)
    test = dataset.test
    if dataset.test_valid is not None and len(test):
        test = test[dataset.test_valid.min(axis=1) > 0]
    if len(test) == 0:
        raise ValueError(f"{config.bvh_dir}: no held-out windows (held-out pairs {list(test_pairs)} not found)")
    return test, {"cache": str(path), "data": config.bvh_dir, "test_pairs": dataset.meta["test_pairs"],
                  "test_windows": len(test)}


__all__ = ["held_out_windows", "median_skeletons", "model_dataset", "partner_drift", "window_metrics"]
