"""Real two-person BVH pairs (CMU) in the 22-joint SMPL layout, metres, y-up, 30 fps.

Per file: parse the BVH, pick a skeleton *profile* by the joint names found, scale the figure
(offsets and root translation alike) to metres, drop the profile's non-motion frames, resample
the local transforms to ``skeleton.FPS``, run forward kinematics and read the 22 SMPL joints off
the source joints. Per pair: both persons are grounded together, once per trial.

Profiles:

- ``daz``: the cgspeed DAZ/Poser figure of ``cmu_duets`` (root ``hip``). Mapping: ``DAZ_PROFILE``;
  spine3 = midpoint of chest and neck with chest's rotation; left/right_foot (toes) = the End
  Site of lFoot/rFoot with lFoot/rFoot's rotation. The true rate is 60 fps whatever the header
  says. Metres per unit depend on the subject (the number before the first "_" of the file
  name): 60 -> 1.30, 61 -> 1.22 (``DAZ_SUBJECT_SCALES``); other subjects need ``scale=``.
- ``cmu_mb``: the CMU MotionBuilder-friendly skeleton (root ``Hips``), 1 unit = 0.056444 m,
  fps from the header (120 for CMU), frame 0 (a T-pose) dropped. Mapping: ``CMU_MB_PROFILE``. Its
  spine3 and collars coincide with other joints (zero offsets), so they are derived:
  spine3 = midpoint of Spine1 and Neck1, with Neck's rotation (Neck sits at Spine1 and its
  rotation carries the Spine1 -> Neck1 segment that spine3 lies on); left/right_collar = one
  third of the way from spine3 to LeftArm/RightArm, with LeftShoulder/RightShoulder's rotation.

Rotations: joint 0 is the pelvis world rotation; joint j > 0 is ``W[parent]^T @ W[j]`` with W
the world rotation of joint j's source (a derived joint takes the rotation named above) and
parent the SMPL parent. Positions are exactly the FK positions of the mapped source joints (or
the stated combination of them), at the resampled frames.

Grounding: the floor height of a pair is the 1st percentile, over both persons and all frames,
of the per-frame lowest foot joint (ankles 7, 8 and toes 10, 11); it is subtracted from both
persons' y so that the floor is y = 0.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from mcia.data import bvh as bvh_io
from mcia.data.skeleton import FOOT_JOINTS, FPS, NUM_JOINTS, SMPL_PARENTS

DEFAULT_DUET_DIR = Path("../shared/data/cmu_duets")  # relative to the working directory
DAZ_SUBJECT_SCALES: dict[int, float] = {60: 1.30, 61: 1.22}
CMU_ASF_UNIT_METRES = 0.056444  # CMU FAQ: (1 / 0.45) * 2.54 / 100
FLOOR_PERCENTILE = 1.0


class TwoPersonMotion(NamedTuple):
    positions: np.ndarray  # [2, F, 22, 3] float32, metres, world, y-up, 30 fps
    rotations: np.ndarray  # [2, F, 22, 3, 3] float32; joint 0 world, others relative to SMPL parent
    fps: float
    name: str  # e.g. "60_01+61_01"
    files: tuple[str, str]


class JointSource(NamedTuple):
    """How one SMPL joint is read off a source skeleton.

    kind "joint": position and rotation of source joint ``a``.
    kind "end_site": position of the (first) End Site of joint ``a``, rotation of ``a``.
    kind "between": position ``(1 - t) * A + t * B`` where A, B are source joint names or
    already-computed SMPL joint indices (int); rotation of source joint ``rotation``.
    """

    kind: str
    a: str | int
    b: str | int | None = None
    t: float = 0.0
    rotation: str | None = None


@dataclasses.dataclass(frozen=True)
class SkeletonProfile:
    """A source skeleton family: how to recognise it, map it, scale it and time it."""

    name: str
    root: str
    sources: tuple[JointSource, ...]  # one per SMPL joint, in SMPL order
    metres_per_unit: float | None  # None: by subject, from subject_scales
    subject_scales: tuple[tuple[int, float], ...] = ()
    fps: float | None = None  # None: from the header's Frame Time
    drop_first_frame: bool = False

    def required_joints(self) -> frozenset[str]:
        names = {self.root}
        for s in self.sources:
            for ref in (s.a, s.b, s.rotation):
                if isinstance(ref, str):
                    names.add(ref)
        return frozenset(names)


def _j(name: str) -> JointSource:
    return JointSource("joint", name)


DAZ_PROFILE = SkeletonProfile(
    name="daz",
    root="hip",
    sources=(
        _j("hip"), _j("lThigh"), _j("rThigh"), _j("abdomen"), _j("lShin"), _j("rShin"),
        _j("chest"), _j("lFoot"), _j("rFoot"),
        JointSource("between", "chest", "neck", 0.5, rotation="chest"),
        JointSource("end_site", "lFoot"), JointSource("end_site", "rFoot"),
        _j("neck"), _j("lCollar"), _j("rCollar"), _j("head"), _j("lShldr"), _j("rShldr"),
        _j("lForeArm"), _j("rForeArm"), _j("lHand"), _j("rHand"),
    ),
    metres_per_unit=None,
    subject_scales=tuple(sorted(DAZ_SUBJECT_SCALES.items())),
    fps=60.0,
)

CMU_MB_PROFILE = SkeletonProfile(
    name="cmu_mb",
    root="Hips",
    sources=(
        _j("Hips"), _j("LeftUpLeg"), _j("RightUpLeg"), _j("Spine"), _j("LeftLeg"), _j("RightLeg"),
        _j("Spine1"), _j("LeftFoot"), _j("RightFoot"),
        JointSource("between", "Spine1", "Neck1", 0.5, rotation="Neck"),
        _j("LeftToeBase"), _j("RightToeBase"), _j("Neck1"),
        JointSource("between", 9, "LeftArm", 1.0 / 3.0, rotation="LeftShoulder"),
        JointSource("between", 9, "RightArm", 1.0 / 3.0, rotation="RightShoulder"),
        _j("Head"), _j("LeftArm"), _j("RightArm"),
        _j("LeftForeArm"), _j("RightForeArm"), _j("LeftHand"), _j("RightHand"),
    ),
    metres_per_unit=CMU_ASF_UNIT_METRES,
    fps=None,
    drop_first_frame=True,
)

PROFILES: tuple[SkeletonProfile, ...] = (DAZ_PROFILE, CMU_MB_PROFILE)


# ----------------------------------------------------------------------------------------------
# Profile, subject, scale


def detect_profile(skeleton: bvh_io.BvhSkeleton, source: str = "<skeleton>") -> SkeletonProfile:
    """The profile whose root and required joints ``skeleton`` has; ValueError if none."""
    names = set(skeleton.names)
    for profile in PROFILES:
        if skeleton.names[0] == profile.root and profile.required_joints() <= names:
            return profile
    known = ", ".join(f"{p.name} (root '{p.root}')" for p in PROFILES)
    raise ValueError(
        f"{source}: unknown skeleton (root '{skeleton.names[0]}', {skeleton.num_joints} joints); "
        f"known profiles: {known}"
    )


def subject_number(path: str | os.PathLike) -> int | None:
    """CMU subject number from a file name like ``60_01_scaled.bvh`` (None if not of that form)."""
    match = re.match(r"^(\d+)_", Path(path).name)
    return int(match.group(1)) if match else None


def _metres_per_unit(profile: SkeletonProfile, path: Path, scale: float | None) -> float:
    if scale is not None:
        if not (math.isfinite(scale) and scale > 0):
            raise ValueError(f"{path.name}: scale must be positive, got {scale}")
        return float(scale)
    if profile.metres_per_unit is not None:
        return profile.metres_per_unit
    subject = subject_number(path)
    table = dict(profile.subject_scales)
    if subject not in table:
        raise ValueError(
            f"{path.name}: no metres-per-unit scale known for subject {subject} of the "
            f"'{profile.name}' skeleton (known: {table}); pass scale="
        )
    return table[subject]


# ----------------------------------------------------------------------------------------------
# Resampling


def matrix_to_quaternion(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` to unit quaternions ``[..., 4]`` (w, x, y, z), w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    # Four candidate formulas; use the one with the largest (best-conditioned) denominator.
    cand = np.stack(
        [
            np.stack([1 + m00 + m11 + m22, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1),
            np.stack([R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0], R[..., 0, 2] + R[..., 2, 0]], -1),
            np.stack([R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22, R[..., 1, 2] + R[..., 2, 1]], -1),
            np.stack([R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1], 1 - m00 - m11 + m22], -1),
        ],
        axis=-2,
    )  # [..., 4, 4]: row r is 4 * q * q[r]
    best = np.argmax(np.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], -1), -1)
    q = np.take_along_axis(cand, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quaternion_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternions ``[..., 4]`` (w, x, y, z; normalised here) to rotation matrices ``[..., 3, 3]``."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = np.moveaxis(q / np.linalg.norm(q, axis=-1, keepdims=True), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        axis=-2,
    )


def slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions ``[..., 4]`` at ``t`` (broadcast on ``[...]``)."""
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where(dot[..., None] < 0, -q1, q1)  # shorter arc
    dot = np.clip(np.abs(dot), -1.0, 1.0)
    theta = np.arccos(dot)
    sin_theta = np.sin(theta)
    small = sin_theta < 1e-8
    safe = np.where(small, 1.0, sin_theta)
    w0 = np.where(small, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(small, t, np.sin(t * theta) / safe)
    q = w0[..., None] * q0 + w1[..., None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def resample_local(
    translations: np.ndarray, rotations: np.ndarray, source_fps: float, target_fps: float = FPS
) -> tuple[np.ndarray, np.ndarray]:
    """Resample local transforms ``[F, J, 3]``, ``[F, J, 3, 3]`` from ``source_fps`` to ``target_fps``.

    An integer ratio source/target (within 0.1%: headers round the frame time, e.g. CMU's
    ".0083333") decimates, keeping every k-th frame from frame 0. Otherwise output
    frame n sits at time n / target_fps; translations are interpolated linearly and rotations by
    slerp between the two neighbouring source frames. Output frames cover [0, last source time].
    """
    num_frames = translations.shape[0]
    ratio = source_fps / target_fps
    if num_frames == 0:
        return translations, rotations
    if round(ratio) >= 1 and abs(ratio - round(ratio)) < 1e-3 * ratio:
        step = int(round(ratio))
        return translations[::step], rotations[::step]
    num_out = int(math.floor((num_frames - 1) / ratio + 1e-6)) + 1
    position = np.arange(num_out) * ratio  # in source frames
    lo = np.minimum(np.floor(position).astype(np.int64), num_frames - 1)
    hi = np.minimum(lo + 1, num_frames - 1)
    t = (position - lo)[:, None]  # [T, 1]
    trans = (1.0 - t[..., None]) * translations[lo] + t[..., None] * translations[hi]
    quats = matrix_to_quaternion(rotations)
    rots = quaternion_to_matrix(slerp(quats[lo], quats[hi], np.broadcast_to(t, quats[lo].shape[:-1])))
    return trans, rots


# ----------------------------------------------------------------------------------------------
# One person


def _smpl_from_source(
    profile: SkeletonProfile,
    skeleton: bvh_io.BvhSkeleton,
    world_positions: np.ndarray,
    world_rotations: np.ndarray,
    source: str,
) -> tuple[np.ndarray, np.ndarray]:
    """SMPL positions ``[F, 22, 3]`` and world rotations ``[F, 22, 3, 3]`` from source FK."""
    sites = bvh_io.end_site_positions(skeleton, world_positions, world_rotations)
    index = {name: i for i, name in enumerate(skeleton.names)}
    positions = np.empty(world_positions.shape[:1] + (NUM_JOINTS, 3))
    world = np.empty(world_positions.shape[:1] + (NUM_JOINTS, 3, 3))

    def point(ref: str | int) -> np.ndarray:
        return positions[:, ref] if isinstance(ref, int) else world_positions[:, index[ref]]

    for j, spec in enumerate(profile.sources):
        if spec.kind == "joint":
            positions[:, j] = world_positions[:, index[spec.a]]
            world[:, j] = world_rotations[:, index[spec.a]]
        elif spec.kind == "end_site":
            site = next((e for e, (p, _) in enumerate(skeleton.end_sites) if p == index[spec.a]), None)
            if site is None:
                raise ValueError(f"{source}: joint '{spec.a}' has no End Site (profile '{profile.name}')")
            positions[:, j] = sites[:, site]
            world[:, j] = world_rotations[:, index[spec.a]]
        elif spec.kind == "between":
            positions[:, j] = (1.0 - spec.t) * point(spec.a) + spec.t * point(spec.b)
            world[:, j] = world_rotations[:, index[spec.rotation]]
        else:
            raise ValueError(f"profile '{profile.name}': unknown joint source kind '{spec.kind}'")
    return positions, world


def relative_rotations(world: np.ndarray) -> np.ndarray:
    """SMPL-tree local rotations from world ones, ``[..., 22, 3, 3]``: joint 0 stays world."""
    local = world.copy()
    parents = SMPL_PARENTS[1:]
    local[..., 1:, :, :] = np.swapaxes(world[..., parents, :, :], -1, -2) @ world[..., 1:, :, :]
    return local


def load_bvh_person(
    path: str | os.PathLike, scale: float | None = None
) -> tuple[np.ndarray, np.ndarray, float]:
    """One person of a BVH file in the SMPL layout at 30 fps (not grounded).

    ``scale``: metres per file unit; None takes the profile's (by subject for ``daz``).
    Returns positions ``[F, 22, 3]`` (metres, y-up), rotations ``[F, 22, 3, 3]`` (joint 0 world,
    others relative to the SMPL parent), both float64, and the fps (``skeleton.FPS``).
    """
    path = Path(path)
    data = bvh_io.read_bvh(path)
    profile = detect_profile(data.skeleton, path.name)
    metres = _metres_per_unit(profile, path, scale)
    motion = data.motion[1:] if profile.drop_first_frame else data.motion
    if motion.shape[0] < 1:
        raise ValueError(f"{path.name}: no motion frames")
    source_fps = profile.fps if profile.fps is not None else data.fps
    skeleton = data.skeleton.scaled(metres)
    # Position channels are in file units too; scale them with the offsets.
    translations = bvh_io.local_translations(data.skeleton, motion) * metres
    rotations = bvh_io.local_rotations(data.skeleton, motion)
    translations, rotations = resample_local(translations, rotations, source_fps, FPS)
    world_positions, world_rotations = bvh_io.forward_kinematics_local(
        skeleton.parents, translations, rotations
    )
    positions, world = _smpl_from_source(profile, skeleton, world_positions, world_rotations, path.name)
    if not (np.isfinite(positions).all() and np.isfinite(world).all()):
        raise ValueError(f"{path.name}: non-finite joint positions or rotations after loading")
    return positions, relative_rotations(world), float(FPS)


# ----------------------------------------------------------------------------------------------
# Pairs


def floor_height(positions: np.ndarray) -> float:
    """Floor height of ``positions [2, F, 22, 3]``: 1st percentile of the per-frame lowest foot joint."""
    lowest = positions[:, :, FOOT_JOINTS, 1].min(axis=-1)  # [2, F]
    return float(np.percentile(lowest, FLOOR_PERCENTILE))


def _pair_name(path_a: Path, path_b: Path) -> str:
    def stem(p: Path) -> str:
        s = p.stem
        return s[: -len("_scaled")] if s.endswith("_scaled") else s

    return f"{stem(path_a)}+{stem(path_b)}"


def load_pair(
    path_a: str | os.PathLike,
    path_b: str | os.PathLike,
    scales: tuple[float | None, float | None] = (None, None),
) -> TwoPersonMotion:
    """Two synchronised BVH files as one grounded ``TwoPersonMotion`` (person A = ``path_a``).

    ``scales``: metres per unit for each file (None: the profile's default).
    """
    path_a, path_b = Path(path_a), Path(path_b)
    for p in (path_a, path_b):
        if not p.is_file():
            raise ValueError(f"{p}: partner file not found")
    pos_a, rot_a, fps = load_bvh_person(path_a, scales[0])
    pos_b, rot_b, _ = load_bvh_person(path_b, scales[1])
    if pos_a.shape[0] != pos_b.shape[0]:
        raise ValueError(
            f"{path_a.name} and {path_b.name}: frame counts differ ({pos_a.shape[0]} vs "
            f"{pos_b.shape[0]} at {fps:g} fps); partners must be synchronised"
        )
    positions = np.stack([pos_a, pos_b])
    positions[..., 1] -= floor_height(positions)
    rotations = np.stack([rot_a, rot_b])
    return TwoPersonMotion(
        positions=positions.astype(np.float32),
        rotations=rotations.astype(np.float32),
        fps=fps,
        name=_pair_name(path_a, path_b),
        files=(str(path_a), str(path_b)),
    )


_TRIAL_NAME = re.compile(r"^(\d+)_(\d+)(?:_scaled)?\.bvh$", re.IGNORECASE)


def find_pairs(directory: str | os.PathLike) -> list[tuple[str, Path, Path]]:
    """Partner files in ``directory`` as ``(trial, path_a, path_b)``, sorted by trial.

    Files named ``<subject>_<trial>[_scaled].bvh`` (``60_01_scaled.bvh``, ``18_01.bvh``) of
    exactly two subjects pair by trial number; the lower subject number is person A. A
    directory holding exactly two BVH files of other names pairs those two (sorted by name;
    trial = "<stem a>+<stem b>"). A trial with only one subject's file is an error.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise ValueError(f"{directory}: not a directory")
    files = sorted(p for p in directory.iterdir() if p.suffix.lower() == ".bvh" and p.is_file())
    if not files:
        raise ValueError(f"{directory}: no BVH files")
    parsed = {p: _TRIAL_NAME.match(p.name) for p in files}
    if all(parsed.values()):
        subjects = sorted({int(m.group(1)) for m in parsed.values()})
        if len(subjects) == 2:
            by_trial: dict[str, dict[int, list[Path]]] = {}
            for p, m in parsed.items():
                trial = f"{int(m.group(2)):02d}"
                by_trial.setdefault(trial, {}).setdefault(int(m.group(1)), []).append(p)
            pairs = []
            for trial in sorted(by_trial):
                entry = by_trial[trial]
                for subject in subjects:
                    if subject not in entry:
                        other = entry[subjects[0] if subject == subjects[1] else subjects[1]][0]
                        raise ValueError(
                            f"{directory / other.name}: missing partner file for trial {trial} "
                            f"(no file of subject {subject})"
                        )
                    if len(entry[subject]) > 1:
                        names = ", ".join(p.name for p in entry[subject])
                        raise ValueError(f"{directory}: several files for subject {subject} trial {trial}: {names}")
                pairs.append((trial, entry[subjects[0]][0], entry[subjects[1]][0]))
            return pairs
    if len(files) == 2:
        return [(_pair_name(files[0], files[1]), files[0], files[1])]
    names = ", ".join(p.name for p in files[:6]) + (" ..." if len(files) > 6 else "")
    raise ValueError(
        f"{directory}: cannot pair {len(files)} BVH files ({names}); expected <subject>_<trial>.bvh "
        "files of exactly two subjects, or exactly two BVH files"
    )


def load_duets(
    directory: str | os.PathLike = DEFAULT_DUET_DIR, trials: Sequence[str | int] | None = None
) -> list[TwoPersonMotion]:
    """Every pair of ``directory`` (default ``../shared/data/cmu_duets``), or only ``trials``.

    ``trials``: trial numbers as ints or strings ("01" or 1). Unknown trials are an error.
    """
    directory = Path(directory).resolve()
    pairs = find_pairs(directory)
    if trials is not None:
        wanted = {int(t) if str(t).isdigit() else str(t) for t in trials}
        key = lambda trial: int(trial) if trial.isdigit() else trial  # noqa: E731
        found = {key(trial) for trial, _, _ in pairs}
        missing = wanted - found
        if missing:
            raise ValueError(f"{directory}: trials {sorted(map(str, missing))} not found (have {sorted(map(str, found))})")
        pairs = [p for p in pairs if key(p[0]) in wanted]
    return [load_pair(a, b) for _, a, b in pairs]
