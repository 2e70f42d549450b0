"""The windowed two-person dataset: canonical feature windows, split by trial, cached on disk.

Three source layouts are read: a directory of BVH partner pairs (CMU duets, :mod:`mcia.data.cmu`),
InterHuman's ``motions_processed/person{1,2}/*.npy`` (:mod:`mcia.data.interhuman`; its
``test.txt`` names the held-out clips, ``ignore_list.txt`` the skipped ones) and the SBU Kinect layout ``<set>/<class>/<take>/skeleton_pos.txt`` (:mod:`mcia.data.sbu`;
research use only, cite Yun et al. 2012), told apart by what the directory holds. SBU sequences
are short, so a sequence shorter than a window (but at least ``min_frames`` long) gives one
window padded with its last frame, and the padded frames are marked invalid; SBU's rotations are
marked invalid feature-wise. The masks travel with the dataset (``train_valid``/``test_valid``
per frame, ``feature_valid`` per feature) and the training loss ignores what they mark.

A window is ``window`` frames of features ``[2, window, 262]`` computed from ``window + 1``
frames of positions (the last frame only feeds the velocities and contacts), canonicalised to
person A at its first frame (docs/METHOD.md §2). Trials are split whole (never windows) into train and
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
from mcia.data import cmu, fetch, interhuman, sbu
from mcia.data.skeleton import FPS, PELVIS

# Bump when the meaning of cached arrays changes.
CACHE_VERSION = 2

# Held-out pairs (docs/METHOD.md §1: split by trial). 05 and 12 are clean trials (no glitch notes in
# SOURCE.md) with typical partner distances (medians 0.81 and 0.68 m).
DEFAULT_TEST_TRIALS = ("05", "12")


def source_field():
    """The source-data setting (``--data``, formerly ``--bvh-dir``), shared by every config that reads
    the raw data. Default: the salsa duets in the data folder (``MCIA_DATA``, else ``../shared/data``
    beside the checkout, else the user's data home; see :mod:`mcia.data.fetch`), never the working directory."""
    return dataclasses.field(default=str(fetch.data_dir() / "cmu_duets"), metadata={"flag": "data", "aliases": ("bvh-dir",)})


def cache_field():
    """The dataset-cache setting (``--cache``; ``--cache-dir`` and ``--data-cache`` are former names;
    ``--data-dir``, which meant the cache in some commands and the source in others, is gone),
    shared by every config that reads the windowed dataset."""
    return dataclasses.field(default="data", metadata={"aliases": ("cache-dir", "data-cache")})


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """Where the data comes from and how it is cut into windows."""

    bvh_dir: str = source_field()  # source data: BVH pairs, or the SBU layout (detected)
    cache: str = cache_field()  # dataset cache directory (ignored by git)
    window: int = 40  # frames of features per window, at 30 fps
    stride: int = 5  # frames between window starts
    # Held-out trials (BVH: trial numbers) or participant sets (SBU); empty: the layout's default
    # (DEFAULT_TEST_TRIALS, or sbu.DEFAULT_TEST_SETS).
    test_trials: tuple[str, ...] = ()
    classes: tuple[str, ...] = sbu.FIGHTING_CLASSES  # SBU classes to read (ignored for BVH)
    min_frames: int = 21  # shorter sequences are dropped; between this and window + 1: padded

    def resolved_test_trials(self) -> tuple[str, ...]:
        if self.test_trials:
            return tuple(self.test_trials)
        if interhuman.is_interhuman_layout(self.bvh_dir):
            return interhuman.test_names(self.bvh_dir)
        return sbu.DEFAULT_TEST_SETS if sbu.is_sbu_layout(self.bvh_dir) else DEFAULT_TEST_TRIALS


class MotionDataset(NamedTuple):
    """Un-normalised canonical windows and the training split's normalisation statistics."""

    train: np.ndarray  # [N, 2, window, 262]
    test: np.ndarray  # [M, 2, window, 262]
    stats: rep.NormStats  # mean/std [262] from the training split (valid frames only)
    meta: dict
    train_valid: np.ndarray | None = None  # [N, window] 1 where the frame is real data
    test_valid: np.ndarray | None = None  # [M, window]
    feature_valid: np.ndarray | None = None  # [262] 1 where the source has the feature

    def train_mask(self) -> np.ndarray:
        """``[N, 1, window, 262]`` loss mask of the training windows (broadcasts over persons)."""
        return _loss_mask(self.train, self.train_valid, self.feature_valid)

    def test_mask(self) -> np.ndarray:
        """``[M, 1, window, 262]`` loss mask of the held-out windows."""
        return _loss_mask(self.test, self.test_valid, self.feature_valid)


def _loss_mask(x: np.ndarray, frames: np.ndarray | None, features: np.ndarray | None) -> np.ndarray:
    n, _, w, d = x.shape
    fr = np.ones((n, w), np.float32) if frames is None else np.asarray(frames, np.float32)
    fe = np.ones((d,), np.float32) if features is None else np.asarray(features, np.float32)
    return fr[:, None, :, None] * fe[None, None, None, :]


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


_window_features_norot = jax.jit(jax.vmap(lambda p: rep.window_features(p, None)[0]))


def motion_windows(
    motion: cmu.TwoPersonMotion, window: int, stride: int, min_frames: int | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """All canonical feature windows of one trial and their frame validity.

    -> (``[n, 2, window, 262]`` float32, ``[n, window]`` float32). A trial of ``F`` frames with
    ``min_frames <= F < window + 1`` gives one window padded with its last frame; its frames from
    ``F - 1`` on are invalid (the last real frame has no velocity). ``min_frames=None``: no padding.
    """
    frames = motion.positions.shape[1]
    starts = window_starts(frames, window, stride)
    valid_len = window
    if len(starts) == 0:
        if min_frames is None or frames < max(min_frames, 2):
            return np.zeros((0, 2, window, rep.FEATURE_DIM), np.float32), np.zeros((0, window), np.float32)
        starts = np.zeros((1,), np.int64)
        valid_len = frames - 1
    idx = np.minimum(starts[:, None] + np.arange(window + 1)[None, :], frames - 1)  # [n, window+1]
    pos = np.moveaxis(motion.positions[:, idx], 1, 0)  # [n, 2, window+1, 22, 3]
    rot = None if motion.rotations is None else np.moveaxis(motion.rotations[:, idx], 1, 0)
    out = []
    for i in range(0, len(starts), 256):  # bounded batches keep memory flat on long trials
        if rot is None:
            out.append(np.asarray(_window_features_norot(pos[i : i + 256])))
        else:
            out.append(np.asarray(_window_features(pos[i : i + 256], rot[i : i + 256])))
    valid = np.zeros((len(starts), window), np.float32)
    valid[:, :valid_len] = 1.0
    return np.concatenate(out).astype(np.float32), valid


def trial_of(motion: cmu.TwoPersonMotion) -> str:
    """The split unit of a motion: the trial number NN of a ``60_NN+61_NN`` pair, the
    participant set of an SBU sequence (``s01s02/08/002`` -> ``s01s02``), or the pair name."""
    if "/" in motion.name:
        return sbu.set_of(motion)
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
    test_set = held_out_trials(trials, config.resolved_test_trials())
    sbu_layout = any(m.rotations is None for m in motions)
    min_frames = config.min_frames if sbu_layout else None
    train, test = [], []
    dropped = 0
    for motion, trial in zip(motions, trials):
        windows = motion_windows(motion, config.window, config.stride, min_frames)
        dropped += len(windows[0]) == 0
        (test if trial in test_set else train).append(windows)
    if not train or sum(len(w) for w, _ in train) == 0:
        raise ValueError("no training windows: every loaded pair is held out or too short")
    empty = (np.zeros((0, 2, config.window, rep.FEATURE_DIM), np.float32), np.zeros((0, config.window), np.float32))
    train_x, train_v = (np.concatenate(a) for a in zip(*train))
    test_x, test_v = (np.concatenate(a) for a in zip(*test)) if test else empty
    feature_valid = sbu.FEATURE_VALID.copy() if sbu_layout else np.ones((rep.FEATURE_DIM,), np.float32)
    stats = rep.compute_norm_stats(train_x.transpose(0, 2, 1, 3)[train_v > 0])  # valid frames only
    hip = np.concatenate([horizontal_partner_distance(m.positions) for m in motions])
    train_hip = np.concatenate(
        [horizontal_partner_distance(m.positions) for m, t in zip(motions, trials) if t not in test_set]
    )
    contacts = train_x[..., rep.CONTACTS].transpose(0, 2, 1, 3)[train_v > 0]
    meta = {
        "source": "sbu_kinect" if sbu_layout else "interhuman" if motions[0].files[0].endswith(".npy") else "bvh_pairs",
        "pairs": len(motions),
        "train_pairs": sorted(set(t for t in trials if t not in test_set)),
        "test_pairs": sorted(set(t for t in trials if t in test_set)),
        "frames_per_person": int(sum(m.positions.shape[1] for m in motions)),
        "fps": FPS,
        "feature_dim": rep.FEATURE_DIM,
        "window": config.window,
        "stride": config.stride,
        "windows": int(len(train_x) + len(test_x)),
        "train_windows": int(len(train_x)),
        "test_windows": int(len(test_x)),
        "padded_windows": int((train_v.min(axis=1) == 0).sum() + (test_v.min(axis=1) == 0).sum()),
        "dropped_sequences": int(dropped),
        "valid_features": int(feature_valid.sum()),
        "median_partner_hip_distance_m": float(np.median(hip)),
        "train_median_partner_hip_distance_m": float(np.median(train_hip)),
        "foot_contact_share": float(contacts.max(axis=-1).mean()),
        "source_sha256": source_digests,
        "cache_version": CACHE_VERSION,
    }
    if sbu_layout:
        meta["classes"] = sorted(set(m.name.split("/")[1] for m in motions))
        meta["terms"] = "SBU Kinect Interaction: research use only; cite Yun et al., CVPR Workshops (HAU3D) 2012"
    return MotionDataset(train_x, test_x, stats, meta, train_v, test_v, feature_valid)


def cache_key(config: DatasetConfig, source_digests: dict) -> str:
    """Digest of everything the cached arrays depend on."""
    sbu_layout = sbu.is_sbu_layout(config.bvh_dir)
    payload = json.dumps(
        {
            "sources": source_digests,
            "window": config.window,
            "stride": config.stride,
            "test": sorted(config.resolved_test_trials()),
            "classes": sorted(config.classes) if sbu_layout else None,
            "min_frames": config.min_frames if sbu_layout else None,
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
        train_valid=dataset.train_valid,
        test_valid=dataset.test_valid,
        feature_valid=dataset.feature_valid,
    )
    os.replace(tmp, path)


def load_cached(path: str | os.PathLike) -> MotionDataset:
    """Read a dataset file written by :func:`prepare`."""
    with np.load(path) as z:
        return MotionDataset(
            z["train"], z["test"], rep.NormStats(z["mean"], z["std"]), json.loads(str(z["meta"])),
            z["train_valid"], z["test_valid"], z["feature_valid"],
        )


def _sources(config: DatasetConfig) -> tuple[str, list[Path], object]:
    """(layout name, source files, loader thunk) of ``config.bvh_dir``."""
    if sbu.is_sbu_layout(config.bvh_dir):
        files = [p for *_, p in sbu.find_sequences(config.bvh_dir)]
        return "sbu", files, lambda: sbu.load_sbu(config.bvh_dir, config.classes)
    if interhuman.is_interhuman_layout(config.bvh_dir):
        names = interhuman.clip_names(config.bvh_dir)
        if not names:
            raise ValueError(f"{config.bvh_dir}/motions_processed/person1: no .npy motion files")
        base = Path(config.bvh_dir) / "motions_processed"
        files = [p for n in names for p in (base / "person1" / f"{n}.npy", base / "person2" / f"{n}.npy") if p.is_file()]
        return "interhuman", files, lambda: interhuman.load_interhuman(config.bvh_dir, names)
    pairs = cmu.find_pairs(config.bvh_dir)
    if not pairs:
        raise ValueError(f"{config.bvh_dir}: no usable BVH pair found")
    files = [p for _, a, b in pairs for p in (a, b)]
    return "duets", files, lambda: [cmu.load_pair(a, b) for _, a, b in pairs]


def prepare(config: DatasetConfig = DatasetConfig(), verbose: bool = False) -> tuple[MotionDataset, Path, bool]:
    """Load, window and cache the dataset of ``config.bvh_dir`` (BVH pairs or the SBU layout);
    reuse the cache when nothing changed.

    Returns (dataset, cache file, rebuilt?).
    """
    layout, files, load = _sources(config)
    root = Path(config.bvh_dir)
    digests = {}
    for p in files:
        name = Path(p).name if layout == "duets" else str(Path(p).relative_to(root))
        digests[name] = file_digest(p)
    path = Path(config.cache) / f"{layout}_{cache_key(config, digests)}.npz"
    if path.exists():
        try:
            return load_cached(path), path, False
        except (OSError, ValueError, KeyError):
            pass  # a damaged cache is rebuilt, never trusted
    motions = load()
    dataset = build_dataset(motions, config, digests)
    _save_atomic(path, dataset)
    return dataset, path, True
