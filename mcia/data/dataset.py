"""The windowed two-person dataset: canonical feature windows, split by trial, cached on disk.

A window is ``window`` frames of features ``[2, window, 262]`` computed from ``window + 1``
frames of positions (the last frame only feeds the velocities and contacts), canonicalised to
person A at its first frame (SPEC §2.2). Trials are split whole (never windows) into train and
held-out pairs. The cache is keyed by the SHA-256 of the source files and the window settings,
so editing or replacing a source file rebuilds it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import NamedTuple, Sequence

import jax
import numpy as np

from mcia import representation as rep
from mcia.data import cmu
from mcia.data.skeleton import FPS, PELVIS

# Bump when the meaning of cached arrays changes.
CACHE_VERSION = 1

# Held-out pairs (SPEC §2: split by trial). 05 and 12 are clean trials (no glitch notes in
# SOURCE.md) with typical partner distances (medians 0.81 and 0.68 m).
DEFAULT_TEST_TRIALS = ("05", "12")


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """Where the data comes from and how it is cut into windows."""

    bvh_dir: str = str(cmu.DEFAULT_DUET_DIR)
    out: str = "data"  # cache directory (ignored by git)
    window: int = 40  # frames of features per window, at 30 fps
    stride: int = 5  # frames between window starts
    test_trials: tuple[str, ...] = DEFAULT_TEST_TRIALS


class MotionDataset(NamedTuple):
    """Un-normalised canonical windows and the training split's normalisation statistics."""

    train: np.ndarray  # [N, 2, window, 262]
    test: np.ndarray  # [M, 2, window, 262]
    stats: rep.NormStats  # mean/std [262] from the training split
    meta: dict


def file_digest(path: str | os.PathLike) -> str:
    """SHA-256 hex digest of one file."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def horizontal_partner_distance(positions: np.ndarray) -> np.ndarray:
    """Pelvis distance on the ground plane. positions [2, F, 22, 3] -> [F] metres."""
    d = positions[0, :, PELVIS, [0, 2]] - positions[1, :, PELVIS, [0, 2]]  # [2(xz), F]
    return np.sqrt((d**2).sum(axis=0))


def window_starts(frames: int, window: int, stride: int) -> np.ndarray:
    """Start frames of the windows of ``window + 1`` position frames that fit in ``frames``."""
    if frames < window + 1:
        return np.zeros((0,), np.int64)
    return np.arange(0, frames - window, stride)


_window_features = jax.jit(jax.vmap(lambda p, r: rep.window_features(p, r)[0]))


def motion_windows(motion: cmu.TwoPersonMotion, window: int, stride: int) -> np.ndarray:
    """All canonical feature windows of one trial. -> [n, 2, window, 262] float32."""
    starts = window_starts(motion.positions.shape[1], window, stride)
    if len(starts) == 0:
        return np.zeros((0, 2, window, rep.FEATURE_DIM), np.float32)
    idx = starts[:, None] + np.arange(window + 1)[None, :]  # [n, window+1]
    pos = np.moveaxis(motion.positions[:, idx], 1, 0)  # [n, 2, window+1, 22, 3]
    rot = np.moveaxis(motion.rotations[:, idx], 1, 0)  # [n, 2, window+1, 22, 3, 3]
    out = []
    for i in range(0, len(starts), 256):  # bounded batches keep memory flat on long trials
        out.append(np.asarray(_window_features(pos[i : i + 256], rot[i : i + 256])))
    return np.concatenate(out).astype(np.float32)


def trial_of(motion: cmu.TwoPersonMotion) -> str:
    """The trial number NN of a ``60_NN+61_NN`` pair (or the pair name for other data)."""
    first = motion.name.split("+")[0]
    parts = first.split("_")
    return parts[1] if len(parts) > 1 else first


def held_out_trials(trials: Sequence[str], requested: Sequence[str]) -> set[str]:
    """The held-out trials: the requested ones that are present; when none of them is (a user's
    own directory), the last two trials in sorted order if at least three pairs remain for
    training, otherwise none (everything trains, and validation is skipped)."""
    present = set(requested) & set(trials)
    if present:
        return present
    ordered = sorted(set(trials))
    return set(ordered[-2:]) if len(ordered) >= 5 else set()


def build_dataset(
    motions: Sequence[cmu.TwoPersonMotion], config: DatasetConfig, source_digests: dict
) -> MotionDataset:
    """Cut trials into windows, split by trial, compute the training statistics."""
    trials = [trial_of(m) for m in motions]
    test_set = held_out_trials(trials, config.test_trials)
    train, test = [], []
    for motion, trial in zip(motions, trials):
        (test if trial in test_set else train).append(motion_windows(motion, config.window, config.stride))
    if not train or sum(len(w) for w in train) == 0:
        raise ValueError("no training windows: every loaded pair is held out or too short")
    train_x = np.concatenate(train)
    test_x = np.concatenate(test) if test else np.zeros((0, 2, config.window, rep.FEATURE_DIM), np.float32)
    stats = rep.compute_norm_stats(train_x)
    hip = np.concatenate([horizontal_partner_distance(m.positions) for m in motions])
    train_hip = np.concatenate(
        [horizontal_partner_distance(m.positions) for m, t in zip(motions, trials) if t not in test_set]
    )
    contacts = train_x[..., rep.CONTACTS]
    meta = {
        "pairs": len(motions),
        "train_pairs": sorted(t for t in trials if t not in test_set),
        "test_pairs": sorted(t for t in trials if t in test_set),
        "frames_per_person": int(sum(m.positions.shape[1] for m in motions)),
        "fps": FPS,
        "feature_dim": rep.FEATURE_DIM,
        "window": config.window,
        "stride": config.stride,
        "windows": int(len(train_x) + len(test_x)),
        "train_windows": int(len(train_x)),
        "test_windows": int(len(test_x)),
        "median_partner_hip_distance_m": float(np.median(hip)),
        "train_median_partner_hip_distance_m": float(np.median(train_hip)),
        "foot_contact_share": float(contacts.max(axis=-1).mean()),
        "source_sha256": source_digests,
        "cache_version": CACHE_VERSION,
    }
    return MotionDataset(train_x, test_x, stats, meta)


def cache_key(config: DatasetConfig, source_digests: dict) -> str:
    """Digest of everything the cached arrays depend on."""
    payload = json.dumps(
        {
            "sources": source_digests,
            "window": config.window,
            "stride": config.stride,
            "test": sorted(config.test_trials),
            "version": CACHE_VERSION,
        },
        sort_keys=True,
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:16]


def _save_atomic(path: Path, dataset: MotionDataset) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp.npz")
    os.close(fd)
    np.savez(
        tmp,
        train=dataset.train,
        test=dataset.test,
        mean=np.asarray(dataset.stats.mean),
        std=np.asarray(dataset.stats.std),
        meta=np.array(json.dumps(dataset.meta)),
    )
    os.replace(tmp, path)


def load_cached(path: str | os.PathLike) -> MotionDataset:
    """Read a dataset file written by :func:`prepare`."""
    with np.load(path) as z:
        return MotionDataset(
            z["train"], z["test"], rep.NormStats(z["mean"], z["std"]), json.loads(str(z["meta"]))
        )


def prepare(config: DatasetConfig = DatasetConfig(), verbose: bool = False) -> tuple[MotionDataset, Path, bool]:
    """Load, window and cache the duet dataset; reuse the cache when nothing changed.

    Returns (dataset, cache file, rebuilt?).
    """
    pairs = cmu.find_pairs(config.bvh_dir)
    if not pairs:
        raise ValueError(f"{config.bvh_dir}: no usable BVH pair found")
    digests = {}
    for _, path_a, path_b in pairs:
        for p in (path_a, path_b):
            digests[Path(p).name] = file_digest(p)
    path = Path(config.out) / f"duets_{cache_key(config, digests)}.npz"
    if path.exists():
        try:
            return load_cached(path), path, False
        except (OSError, ValueError, KeyError):
            pass  # a damaged cache is rebuilt, never trusted
    motions = [cmu.load_pair(a, b) for _, a, b in pairs]
    dataset = build_dataset(motions, config, digests)
    _save_atomic(path, dataset)
    return dataset, path, True
