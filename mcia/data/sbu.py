"""SBU Kinect Interaction (v2.0, clean) skeletons in the 22-joint SMPL layout.

Research use only; cite Yun et al., "Two-person Interaction Detection Using Body-Pose Features
and Multiple Instance Learning", CVPR Workshops (HAU3D) 2012.

Layout: ``<root>/<set>/<class>/<take>/skeleton_pos.txt``, one CSV row a frame:
``frame#, A1x, A1y, A1z, ..., A15z, B1x, ..., B15z`` (91 numbers), normalised coordinates whose
inverse (the dataset's README) gives millimetres in a camera-centred, right-handed, roughly
y-up frame. Frames are 15 fps.

What the loader does, in order:

1. **Units**: README inverse, then metres.
2. **Levelling, per set** (one camera placement per participant set): a plane
   ``y = a x + b z + c`` is fitted by least squares to the lower FOOT joint of every frame and
   person of *every* sequence of the set (all classes), three times, each time keeping the points
   within 5 cm below / 5 cm above the last fit (lifted feet and tracking spikes drop out). The
   minimal rotation taking the plane's normal to +Y levels the set; the set is then shifted so
   that the plane sits ``ANKLE_HEIGHT_M`` below the FOOT joints (a planted Kinect FOOT joint is
   an ankle, SMPL's ankle is about 8 cm above the floor), i.e. the floor is y = 0.
3. **30 fps**: linear interpolation of positions (``2 F - 1`` frames from ``F``).
4. **22 joints** from 15 (``KINECT_TO_SMPL`` and the rules in :func:`kinect_to_smpl`): measured
   joints map one to one (FOOT -> ankle, HAND -> wrist); pelvis = midpoint of the hips; spine1 =
   midpoint of pelvis and TORSO; spine2 = TORSO; spine3 = midpoint of TORSO and NECK; collars =
   one third of the way from spine3 to each shoulder (the rule of the CMU MotionBuilder profile);
   toes = ankle + ``TOE_FORWARD_M`` along the person's horizontal facing direction and
   ``TOE_DROP_M`` lower (never below the floor).
5. No rotations: the representation gets identity 6D rotations and the dataset's feature
   validity mask marks the rotation slice as absent (``FEATURE_VALID``), so training ignores it.
   Derived joints count as valid (they follow rigidly from measured ones).

A and B are the file's first and second 45 numbers; they are not roles and not one image side
across sets (SOURCE.md), which the person-swap augmentation makes harmless.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from mcia import representation as rep
from mcia.data.cmu import TwoPersonMotion
from mcia.data.skeleton import FPS, NUM_JOINTS

SOURCE_FPS = 15.0
KINECT_JOINTS = (
    "HEAD", "NECK", "TORSO", "LEFT_SHOULDER", "LEFT_ELBOW", "LEFT_HAND", "RIGHT_SHOULDER",
    "RIGHT_ELBOW", "RIGHT_HAND", "LEFT_HIP", "LEFT_KNEE", "LEFT_FOOT", "RIGHT_HIP", "RIGHT_KNEE",
    "RIGHT_FOOT",
)
NUM_KINECT_JOINTS = 15
COLUMNS = 1 + 2 * NUM_KINECT_JOINTS * 3  # 91
CLASSES = {
    "01": "approaching", "02": "departing", "03": "kicking", "04": "pushing",
    "05": "shaking_hands", "06": "hugging", "07": "exchanging", "08": "punching",
}
FIGHTING_CLASSES = ("03", "04", "08")
# Held-out participant sets (split by set, never by sequence): the last three in sorted order;
# one (s06s04) with A on the right, two with A on the left, all three with every fighting class.
DEFAULT_TEST_SETS = ("s06s04", "s07s01", "s07s03")

ANKLE_HEIGHT_M = 0.08
TOE_FORWARD_M = 0.13
TOE_DROP_M = 0.06
LEVEL_BAND_M = 0.05

# SMPL joint <- Kinect joint, for the joints the sensor measures (0-based Kinect indices).
KINECT_TO_SMPL = {
    1: 9,  # left_hip <- LEFT_HIP
    2: 12,  # right_hip <- RIGHT_HIP
    4: 10,  # left_knee
    5: 13,  # right_knee
    7: 11,  # left_ankle <- LEFT_FOOT
    8: 14,  # right_ankle <- RIGHT_FOOT
    12: 1,  # neck
    15: 0,  # head
    16: 3,  # left_shoulder
    17: 6,  # right_shoulder
    18: 4,  # left_elbow
    19: 7,  # right_elbow
    20: 5,  # left_wrist <- LEFT_HAND
    21: 8,  # right_wrist <- RIGHT_HAND
}
_FOOT = (11, 14)  # Kinect LEFT_FOOT, RIGHT_FOOT


def _feature_valid() -> np.ndarray:
    valid = np.ones((rep.FEATURE_DIM,), np.float32)
    valid[rep.ROTATIONS] = 0.0
    return valid


FEATURE_VALID = _feature_valid()  # [262]: 0 on the rotation slice, which Kinect does not measure


class SbuSequence(NamedTuple):
    set: str  # e.g. "s01s02"
    cls: str  # e.g. "08"
    take: str  # e.g. "002"
    path: Path
    positions: np.ndarray  # [2, F, 15, 3] metres, camera frame, 15 fps


# ---------------------------------------------------------------------------------- reading


def read_skeleton_file(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """One ``skeleton_pos.txt`` -> (frame numbers ``[F]`` int, positions ``[2, F, 15, 3]`` metres
    in the camera frame). Malformed rows raise ``ValueError`` naming ``file:line``."""
    path = Path(path)
    rows, frames = [], []
    with open(path, newline="") as f:
        for lineno, line in enumerate(f, start=1):
            text = line.strip()
            if not text:
                continue
            cells = [c.strip() for c in text.split(",")]
            if cells and cells[-1] == "":
                cells = cells[:-1]  # a trailing comma is harmless
            if len(cells) != COLUMNS:
                raise ValueError(f"{path}:{lineno}: expected {COLUMNS} comma-separated numbers "
                                 f"(frame + 2 x 15 joints x 3), found {len(cells)}")
            try:
                values = [float(c) for c in cells]
            except ValueError:
                bad = next(c for c in cells if not _is_number(c))
                raise ValueError(f"{path}:{lineno}: not a number: {bad!r}") from None
            if not np.all(np.isfinite(values)):
                raise ValueError(f"{path}:{lineno}: NaN or infinite value")
            frames.append(values[0])
            rows.append(values[1:])
    if not rows:
        raise ValueError(f"{path}: no frames")
    frame_numbers = np.asarray(frames)
    if np.any(frame_numbers != np.round(frame_numbers)):
        raise ValueError(f"{path}: frame numbers must be integers")
    frame_numbers = frame_numbers.astype(np.int64)
    gaps = np.nonzero(np.diff(frame_numbers) != 1)[0]
    if len(gaps):
        i = int(gaps[0])
        raise ValueError(f"{path}: frame numbers jump from {frame_numbers[i]} to {frame_numbers[i + 1]} "
                         f"(rows {i + 1}, {i + 2}); frames must be consecutive")
    norm = np.asarray(rows, np.float64).reshape(-1, 2, NUM_KINECT_JOINTS, 3)
    return frame_numbers, np.moveaxis(denormalize_coordinates(norm), 0, 1).astype(np.float32)


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def denormalize_coordinates(norm: np.ndarray) -> np.ndarray:
    """The README's inverse, then metres. ``[..., 3]`` normalised -> ``[..., 3]`` metres."""
    x = 1280.0 - norm[..., 0] * 2560.0
    y = 960.0 - norm[..., 1] * 1920.0
    z = norm[..., 2] * 10000.0 / 7.8125
    return np.stack([x, y, z], axis=-1) / 1000.0


_SET_RE = re.compile(r"^s\d\ds\d\d$")


def find_sequences(root: str | os.PathLike, classes: Sequence[str] | None = None) -> list[tuple[str, str, str, Path]]:
    """``(set, class, take, path)`` of every ``<set>/<class>/<take>/skeleton_pos.txt`` under
    ``root`` (only ``classes`` when given), sorted."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"{root}: not a directory")
    if classes is not None:
        unknown = sorted(set(classes) - set(CLASSES))
        if unknown:
            raise ValueError(f"unknown SBU class(es) {unknown}; known: {sorted(CLASSES)}")
    out = []
    for path in sorted(root.glob("*/*/*/skeleton_pos.txt")):
        take_dir = path.parent
        s, c, t = take_dir.parent.parent.name, take_dir.parent.name, take_dir.name
        if not _SET_RE.match(s) or c not in CLASSES:
            continue
        if classes is None or c in classes:
            out.append((s, c, t, path))
    return out


def is_sbu_layout(root: str | os.PathLike) -> bool:
    """Whether ``root`` holds SBU ``<set>/<class>/<take>/skeleton_pos.txt`` files."""
    root = Path(root)
    return root.is_dir() and any(True for _ in root.glob("s??s??/??/*/skeleton_pos.txt"))


# ---------------------------------------------------------------------------------- levelling


def fit_floor(points: np.ndarray, iterations: int = 3, band: float = LEVEL_BAND_M) -> np.ndarray:
    """Robust plane ``y = a x + b z + c`` through foot points ``[K, 3]`` -> ``(a, b, c)``."""
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 3:
        raise ValueError(f"fit_floor: need [K >= 3, 3] points, got {points.shape}")
    keep = np.ones(len(points), bool)
    coef = np.zeros(3)
    for _ in range(iterations + 1):
        p = points[keep]
        a = np.stack([p[:, 0], p[:, 2], np.ones(len(p))], axis=1)
        coef, *_ = np.linalg.lstsq(a, p[:, 1], rcond=None)
        resid = points[:, 1] - (coef[0] * points[:, 0] + coef[1] * points[:, 2] + coef[2])
        new_keep = np.abs(resid) < band
        if new_keep.sum() < 3:
            break
        keep = new_keep
    return coef


def rotation_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """The minimal rotation ``[3, 3]`` taking unit vector ``u`` to unit vector ``v`` (not opposite)."""
    u, v = u / np.linalg.norm(u), v / np.linalg.norm(v)
    axis = np.cross(u, v)
    s, c = np.linalg.norm(axis), float(np.dot(u, v))
    if s < 1e-12:
        return np.eye(3)
    k = axis / s
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + s * kx + (1 - c) * kx @ kx


class Levelling(NamedTuple):
    rotation: np.ndarray  # [3, 3]: camera -> levelled
    height: float  # subtracted from levelled y
    tilt_deg: float  # angle between the camera's y axis and the floor normal


def set_levelling(sequences: Sequence[np.ndarray]) -> Levelling:
    """The levelling of one participant set from its sequences' positions ``[2, F, 15, 3]``."""
    lows = []
    for pos in sequences:
        feet = pos[:, :, list(_FOOT)]  # [2, F, 2, 3]
        lower = np.take_along_axis(feet, np.argmin(feet[..., 1], axis=2)[..., None, None], axis=2)[:, :, 0]
        lows.append(lower.reshape(-1, 3))
    pts = np.concatenate(lows).astype(np.float64)
    a, b, c = fit_floor(pts)
    normal = np.array([-a, 1.0, -b])
    normal /= np.linalg.norm(normal)
    rot = rotation_between(normal, np.array([0.0, 1.0, 0.0]))
    # A point on the plane, levelled, gives the floor's height.
    on_plane = np.array([0.0, c, 0.0])
    plane_y = float((rot @ on_plane)[1])
    tilt = float(np.degrees(np.arccos(np.clip(normal[1], -1, 1))))
    return Levelling(rot, plane_y - ANKLE_HEIGHT_M, tilt)


def apply_levelling(positions: np.ndarray, level: Levelling) -> np.ndarray:
    """``[..., 3]`` camera metres -> levelled, floor at y = 0."""
    out = positions @ level.rotation.T
    out[..., 1] -= level.height
    return out


# ---------------------------------------------------------------------------------- joints


def resample_linear(positions: np.ndarray, src_fps: float = SOURCE_FPS, dst_fps: float = FPS) -> np.ndarray:
    """Linear resampling along axis 1 of ``[P, F, J, 3]`` -> ``[P, F', J, 3]`` (F' frames of
    ``dst_fps`` within the source's span)."""
    f = positions.shape[1]
    t = np.arange(0, (f - 1) / src_fps + 1e-9, 1.0 / dst_fps) * src_fps  # source-frame times
    i0 = np.clip(np.floor(t).astype(int), 0, f - 1)
    i1 = np.clip(i0 + 1, 0, f - 1)
    w = (t - i0)[None, :, None, None]
    return ((1 - w) * positions[:, i0] + w * positions[:, i1]).astype(np.float32)


def kinect_to_smpl(k: np.ndarray) -> np.ndarray:
    """Kinect joints ``[..., 15, 3]`` (levelled, y-up, metres) -> SMPL joints ``[..., 22, 3]``
    by the rules in the module docstring."""
    if k.shape[-2:] != (NUM_KINECT_JOINTS, 3):
        raise ValueError(f"kinect_to_smpl: expected [..., 15, 3], got {k.shape}")
    out = np.zeros(k.shape[:-2] + (NUM_JOINTS, 3), np.float32)
    for smpl, kin in KINECT_TO_SMPL.items():
        out[..., smpl, :] = k[..., kin, :]
    torso, neck = k[..., 2, :], k[..., 1, :]
    pelvis = 0.5 * (k[..., 9, :] + k[..., 12, :])
    out[..., 0, :] = pelvis
    out[..., 3, :] = 0.5 * (pelvis + torso)
    out[..., 6, :] = torso
    spine3 = 0.5 * (torso + neck)
    out[..., 9, :] = spine3
    out[..., 13, :] = spine3 + (out[..., 16, :] - spine3) / 3.0
    out[..., 14, :] = spine3 + (out[..., 17, :] - spine3) / 3.0
    forward = np.asarray(rep.facing_direction(out))  # [..., 3] horizontal unit
    for toe, ankle in ((10, 7), (11, 8)):
        p = out[..., ankle, :] + TOE_FORWARD_M * forward
        p[..., 1] = np.maximum(out[..., ankle, 1] - TOE_DROP_M, 0.0)
        out[..., toe, :] = p
    return out


# ---------------------------------------------------------------------------------- loading


def load_sequences(root: str | os.PathLike, classes: Sequence[str] | None = FIGHTING_CLASSES) -> tuple[list[SbuSequence], dict[str, Levelling]]:
    """Read ``classes`` of every set and the levelling of each set (fitted on *all* classes of
    the set: more planted feet, one camera placement). Positions stay in the camera frame."""
    all_files = find_sequences(root)
    if not all_files:
        raise ValueError(f"{root}: no SBU <set>/<class>/<take>/skeleton_pos.txt files")
    by_set: dict[str, list[np.ndarray]] = {}
    wanted = []
    for s, c, t, path in all_files:
        _, pos = read_skeleton_file(path)
        by_set.setdefault(s, []).append(pos)
        if classes is None or c in classes:
            wanted.append(SbuSequence(s, c, t, path, pos))
    if not wanted:
        raise ValueError(f"{root}: no sequences of classes {list(classes or [])}")
    levels = {s: set_levelling(seqs) for s, seqs in by_set.items()}
    return wanted, levels


def to_motion(seq: SbuSequence, level: Levelling) -> TwoPersonMotion:
    """One sequence -> ``TwoPersonMotion`` (levelled, 30 fps, 22 joints, ``rotations=None``)."""
    pos = resample_linear(apply_levelling(seq.positions.astype(np.float64), level).astype(np.float32))
    return TwoPersonMotion(
        positions=kinect_to_smpl(pos),
        rotations=None,
        fps=float(FPS),
        name=f"{seq.set}/{seq.cls}/{seq.take}",
        files=(str(seq.path), str(seq.path)),
    )


def load_sbu(root: str | os.PathLike, classes: Sequence[str] | None = FIGHTING_CLASSES) -> list[TwoPersonMotion]:
    """Every sequence of ``classes`` under ``root`` as grounded 30 fps 22-joint motions."""
    seqs, levels = load_sequences(root, classes)
    return [to_motion(s, levels[s.set]) for s in seqs]


def set_of(motion: TwoPersonMotion) -> str:
    """The participant set of a motion loaded by :func:`load_sbu` (its split unit)."""
    return motion.name.split("/")[0]
