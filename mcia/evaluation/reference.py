"""The data's reference statistics for the tables, computed from held-out windows or shipped.

A table compares generated motion with the real data: the data's mean jerk (the AUJ reference),
the Gaussian fits of the FID feature sets, the capsule radii of the contact metric, and, for the
reader, the data's own PFC, foot skating, partner contact and the FID floor (two halves of the
real windows against each other). :func:`compute_reference` makes them from dataset windows;
:func:`save_reference` writes them beside a shipped model (``reference.npz``, a few tens of kB)
so the tables rebuild on a fresh clone without the data; :func:`check_reference` compares a
shipped file with a recomputation when the data is present.
"""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mcia import representation as rep
from mcia.evaluation import contact as CT
from mcia.evaluation import motion_metrics as mm
from mcia.evaluation import realism as R

FILE_NAME = "reference.npz"
FORMAT = 1
FLOOR_KEYS = tuple(f"floor_FID_{k[0]}" for k in R.FEATURE_SETS)  # the FID floors (split_half_fid)
SCALARS = ("data_mean_jerk", "body_scale", "data_pfc", "data_foot_skating", "data_partner_contact_share",
           "data_partner_contact_mean_m", "data_partner_hip_distance_m", *FLOOR_KEYS)
# A floor FID is a small difference of large traces (tr A + tr B - 2 tr sqrt(AB) of two halves of
# one set), so the float32 features' rounding on another CPU moves it by up to a few 1e-2 of itself
# while the Gaussians agree to 1e-6 (measured, the shipped files computed on an Intel Xeon: on
# another Xeon floor_FID_k moved by 0.0057 of 1.67; on an AMD EPYC by -0.038 (-2.3 %), the salsa
# model's other floors by <= 4e-4, the fighting model's floor_FID_k by -0.7 %): checked this much looser.
FLOOR_RTOL_FACTOR = 50


def reference_path(model_path: str | Path) -> Path:
    """Where the reference statistics of a shipped ``model.msgpack`` live (the same folder)."""
    return Path(model_path).parent / FILE_NAME


def complete_windows(windows, valid=None) -> np.ndarray:
    """Dataset windows ``[M, 2, W, 262]`` without the ones that have padded frames (``valid [M, W]``)."""
    windows = np.asarray(windows)
    if windows.ndim != 4 or windows.shape[1] != 2:
        raise ValueError(f"reference: windows must be [M, 2, W, 262], got {windows.shape}")
    if valid is not None:
        windows = windows[np.asarray(valid).min(axis=1) > 0]
    if len(windows) < 4:
        raise ValueError(f"reference: need >= 4 complete windows, got {len(windows)}")
    return windows


def compute_reference(windows, valid=None, frames: int = 30, seed: int = 0, source: str = "") -> dict:
    """Reference statistics of held-out dataset windows ``[M, 2, W, 262]``.

    The mean jerk is over every frame of the complete windows (as before); the FID fits, PFC,
    foot skating and partner metrics over each window's last ``frames`` frames, the part a clip
    generates after its observed prefix. -> a flat dict of numpy values (see ``SCALARS``).
    """
    windows = complete_windows(windows, valid)
    if not 3 <= frames <= windows.shape[2]:
        raise ValueError(f"reference: frames must be in [3, {windows.shape[2]}], got {frames}")
    pos = np.asarray(jax.jit(rep.features_to_positions)(jnp.asarray(windows)))  # [M, 2, W, 22, 3]
    gen = pos[:, :, -frames:]
    stats = R.reference_stats(gen)
    radii = CT.bone_radii(pos)
    people = jnp.asarray(gen.reshape(-1, *gen.shape[2:]))
    depth = np.asarray(jax.jit(CT.pair_depth)(jnp.asarray(gen), jnp.asarray(radii)))
    out = {
        "format": np.int32(FORMAT),
        "source": np.array(source),
        "windows": np.int32(len(windows)),
        "frames": np.int32(frames),
        "data_mean_jerk": np.float64(jnp.mean(mm.jerk_curve(jnp.asarray(pos)))),
        "bone_radii": radii,
        "body_scale": np.float64(CT.body_scale(pos)),
        "data_pfc": np.float64(jnp.mean(R.physical_foot_contact(people))),
        "data_foot_skating": np.float64(jnp.mean(mm.foot_skating(people))),
        "data_partner_contact_share": np.float64((depth > CT.DEPTH_THRESHOLD_M).mean()),
        "data_partner_contact_mean_m": np.float64(depth.mean()),
        "data_partner_hip_distance_m": np.float64(jnp.mean(mm.partner_hip_distance(jnp.asarray(gen)))),
    }
    for k, v in R.split_half_fid(gen, seed).items():
        out[f"floor_FID_{k[0]}"] = np.float64(v)
    for k, s in stats.items():
        out[f"{k}_mean"], out[f"{k}_cov"] = s.mean, s.cov
    return out


def feature_stats(reference: dict) -> dict[str, R.GaussianStats]:
    """The FID reference Gaussians ``{feature set: GaussianStats}`` of a reference dict."""
    out = {}
    for k in R.FEATURE_SETS:
        cov = np.asarray(reference[f"{k}_cov"], np.float64)
        out[k] = R.GaussianStats(np.asarray(reference[f"{k}_mean"], np.float64), cov,
                                 np.sqrt(np.maximum(np.diag(cov), 0.0)))
    return out


def save_reference(path: str | Path, reference: dict) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **reference)
    return path


def load_reference(path: str | Path) -> dict:
    """A saved reference as a dict of numpy values; a clear error when missing or of another format."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no reference statistics; with the data present, compute them with "
                         "python -m experiments.reference_stats --model MODEL")
    with np.load(path) as f:
        ref = {k: f[k] for k in f.files}
    missing = sorted({"format", "frames", "bone_radii", *SCALARS,
                      *(f"{k}_{s}" for k in R.FEATURE_SETS for s in ("mean", "cov"))} - set(ref))
    if missing or int(ref["format"]) != FORMAT:
        raise ValueError(f"{path}: not a format-{FORMAT} reference file (missing {missing}); recompute it with "
                         "python -m experiments.reference_stats --model MODEL")
    return ref


def check_reference(stored: dict, recomputed: dict, rtol: float = 1e-3, where: str = "reference") -> None:
    """Raise ValueError naming the first statistic on which ``stored`` and ``recomputed`` differ."""
    for key in ("frames", "windows"):
        if int(stored[key]) != int(recomputed[key]):
            raise ValueError(f"{where}: {key} {int(stored[key])} shipped vs {int(recomputed[key])} in the data; "
                             "recompute with python -m experiments.reference_stats")
    for key in ("bone_radii", *SCALARS, *(f"{k}_{s}" for k in R.FEATURE_SETS for s in ("mean", "cov"))):
        a, b = np.asarray(stored[key], np.float64), np.asarray(recomputed[key], np.float64)
        scale = max(float(np.abs(b).max()), 1e-12)
        tol = FLOOR_RTOL_FACTOR * rtol if key in FLOOR_KEYS else rtol
        if a.shape != b.shape or float(np.abs(a - b).max()) > tol * scale:
            raise ValueError(f"{where}: {key} differs between the shipped file and the data "
                             f"(max |diff| {float(np.abs(a - b).max()) if a.shape == b.shape else a.shape} vs scale "
                             f"{scale:.3g}); recompute with python -m experiments.reference_stats")


def held_out_windows(model, data_dir: str = "", cache_dir: str = "data"):
    """A model's held-out windows ``([M, 2, W, 262], valid [M, W], source dir)`` (its training
    windows when it has no held-out pairs), or None when the source data is absent."""
    from mcia.data.dataset import prepare
    from mcia.evaluation.held_out import model_dataset

    data = model_dataset(model.meta, data_dir, cache_dir)
    if not Path(data.bvh_dir).is_dir():
        return None
    dataset, _, _ = prepare(data)
    if len(dataset.test):
        return dataset.test, dataset.test_valid, data.bvh_dir
    return dataset.train, dataset.train_valid, data.bvh_dir


def reference_for(model_path: str | Path, model, frames: int, data_dir: str = "", cache_dir: str = "data"
                  ) -> tuple[dict, str]:
    """A model's reference statistics: recomputed from its data when present (and checked against
    the shipped file when there is one of the same clip length), else the shipped file.
    -> (statistics, where they come from, for the table's notes)."""
    shipped = reference_path(model_path)
    data = held_out_windows(model, data_dir, cache_dir)
    if data is None:
        ref = load_reference(shipped)
        if int(ref["frames"]) != frames:
            raise ValueError(f"{shipped}: statistics of {int(ref['frames'])}-frame windows, the clips have {frames}; "
                             "without the data they cannot be recomputed")
        return ref, f"shipped `{shipped.name}` ({ref['source']}; the data is not present)"
    windows, valid, source = data
    source = Path(source).name  # the data set's folder name: results name no machine's paths
    ref = compute_reference(windows, valid, frames=frames, source=f"held-out windows of {source}")
    if shipped.is_file():
        stored = load_reference(shipped)
        if int(stored["frames"]) == frames:
            check_reference(stored, ref, where=str(shipped))
            return ref, f"held-out windows of `{source}`, equal to the shipped `{shipped.name}`"
    return ref, f"held-out windows of `{source}`"


def write_reference(model_path: str | Path, model, frames: int, data_dir: str = "", cache_dir: str = "data") -> Path:
    """Compute a model's reference statistics from its data and write them beside it."""
    data = held_out_windows(model, data_dir, cache_dir)
    if data is None:
        raise ValueError(f"{model_path}: the model's data is not present (pass its folder with --data)")
    windows, valid, source = data
    return save_reference(reference_path(model_path),
                          compute_reference(windows, valid, frames=frames, source=f"held-out windows of {source}"))


__all__ = ["FILE_NAME", "FLOOR_KEYS", "FLOOR_RTOL_FACTOR", "SCALARS", "check_reference", "complete_windows",
           "compute_reference", "feature_stats", "held_out_windows", "load_reference", "reference_for",
           "reference_path", "save_reference", "write_reference"]
