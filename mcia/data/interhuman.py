"""InterHuman on-disk format as ``TwoPersonMotion``, so the same model trains on it.

Layout: ``<root>/motions_processed/person1/<name>.npy`` and ``.../person2/<name>.npy``, each a
``[frames, columns]`` array at 30 fps: columns 0:186 are 62 joints x 3 positions (z-up,
metres), then 6D rotations, of which columns 186:312 are the local rotations of SMPL joints
1..21 (the rest, 312:492 in InterHuman, are hand joints and unused).

Conversions:

- Axes: z-up to y-up by the proper rotation of -90 deg about x, ``(x, y, z) -> (x, z, -y)``
  (right-handed in and out). Local rotations of joints 1..21 are relative to the parent, so a
  global change of axes leaves them unchanged.
- 6D -> matrix: the 6 numbers are the first two *columns* of the rotation matrix,
  ``(R00, R10, R20, R01, R11, R21)``; Gram–Schmidt makes them orthonormal and the third column
  is their cross product.
- Joint 0 (pelvis): InterHuman stores no root rotation; it is the identity here. Downstream
  features use the local rotations of joints 1..21 only (feature slice 132:258).
- Grounding (``ground=True``): the same rule as the CMU loader (``cmu.floor_height``), applied
  once per pair.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np

from mcia.data.cmu import TwoPersonMotion, floor_height
from mcia.data.skeleton import FPS, NUM_JOINTS

INTERHUMAN_JOINTS = 62
POSITION_COLUMNS = INTERHUMAN_JOINTS * 3  # 186
ROTATION_COLUMNS = slice(POSITION_COLUMNS, POSITION_COLUMNS + (NUM_JOINTS - 1) * 6)  # 186:312
MIN_COLUMNS = ROTATION_COLUMNS.stop

# z-up -> y-up: new = Z_UP_TO_Y_UP @ old.
Z_UP_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


def rotation_6d_to_matrix(d6: np.ndarray) -> np.ndarray:
    """6D rotations (first two columns of R) ``[..., 6]`` to matrices ``[..., 3, 3]`` (Gram–Schmidt)."""
    d6 = np.asarray(d6, dtype=np.float64)
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / np.linalg.norm(a1, axis=-1, keepdims=True)
    a2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    b2 = a2 / np.linalg.norm(a2, axis=-1, keepdims=True)
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)


def matrix_to_rotation_6d(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``[..., 3, 3]`` to 6D ``[..., 6]``: first column, then second column."""
    R = np.asarray(R)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def load_interhuman_person(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """One person file: positions ``[F, 22, 3]`` (y-up) and rotations ``[F, 22, 3, 3]`` (float64)."""
    path = Path(path)
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as err:
        raise ValueError(f"{path}: cannot read InterHuman motion: {err}") from None
    if data.ndim != 2 or data.shape[1] < MIN_COLUMNS or (data.shape[1] - POSITION_COLUMNS) % 6:
        raise ValueError(
            f"{path}: expected [frames, 186 + 6k] columns with k >= 21 (InterHuman: 492), got shape {data.shape}"
        )
    if data.shape[0] < 1:
        raise ValueError(f"{path}: no frames")
    data = data.astype(np.float64)
    used = np.concatenate([data[:, : NUM_JOINTS * 3], data[:, ROTATION_COLUMNS]], axis=1)
    if not np.isfinite(used).all():
        row = int(np.argwhere(~np.isfinite(used))[0, 0])
        raise ValueError(f"{path}: non-finite value in frame {row}")
    positions = data[:, : NUM_JOINTS * 3].reshape(-1, NUM_JOINTS, 3) @ Z_UP_TO_Y_UP.T
    six = data[:, ROTATION_COLUMNS].reshape(-1, NUM_JOINTS - 1, 6)
    # Gram–Schmidt needs two independent columns; zeros or parallel columns are not a rotation.
    spread = np.linalg.norm(np.cross(six[..., :3], six[..., 3:]), axis=-1)
    if np.any(spread < 1e-8):
        frame, joint = (int(i) for i in np.argwhere(spread < 1e-8)[0])
        raise ValueError(f"{path}: degenerate 6D rotation of joint {joint + 1} in frame {frame}")
    local = rotation_6d_to_matrix(six)
    rotations = np.concatenate([np.broadcast_to(np.eye(3), (data.shape[0], 1, 3, 3)), local], axis=1)
    return positions, rotations


def load_interhuman(
    root: str | os.PathLike, names: Sequence[str] | None = None, ground: bool = True
) -> list[TwoPersonMotion]:
    """Pairs of an InterHuman copy at ``root`` (the folder holding ``motions_processed``).

    ``names``: clip names (file stems) to load; None loads every ``person1/*.npy``, sorted.
    """
    base = Path(root) / "motions_processed"
    first, second = base / "person1", base / "person2"
    if not first.is_dir():
        raise ValueError(f"{first}: not a directory (expected <root>/motions_processed/person1)")
    if names is None:
        names = sorted(p.stem for p in first.glob("*.npy"))
        if not names:
            raise ValueError(f"{first}: no .npy motion files")
    pairs = []
    for name in names:
        path_a, path_b = first / f"{name}.npy", second / f"{name}.npy"
        if not path_a.is_file():
            raise ValueError(f"{path_a}: motion file not found")
        if not path_b.is_file():
            raise ValueError(f"{path_b}: missing partner file (person2) for {path_a.name}")
        pos_a, rot_a = load_interhuman_person(path_a)
        pos_b, rot_b = load_interhuman_person(path_b)
        if pos_a.shape[0] != pos_b.shape[0]:
            raise ValueError(
                f"{path_a} and {path_b}: frame counts differ ({pos_a.shape[0]} vs {pos_b.shape[0]})"
            )
        positions = np.stack([pos_a, pos_b])
        if ground:
            positions[..., 1] -= floor_height(positions)
        pairs.append(
            TwoPersonMotion(
                positions=positions.astype(np.float32),
                rotations=np.stack([rot_a, rot_b]).astype(np.float32),
                fps=float(FPS),
                name=str(name),
                files=(str(path_a), str(path_b)),
            )
        )
    return pairs


def is_interhuman_layout(root: str | os.PathLike) -> bool:
    """Whether ``root`` holds InterHuman's ``motions_processed/person1`` folder."""
    return (Path(root) / "motions_processed" / "person1").is_dir()


def _name_list(path: Path) -> list[str]:
    """Clip names of one of InterHuman's lists (``test.txt``, ``ignore_list.txt``): one a line."""
    if not path.is_file():
        return []
    return [Path(line.strip()).stem for line in path.read_text().splitlines() if line.strip()]


def clip_names(root: str | os.PathLike) -> list[str]:
    """The clips to load: every ``person1/*.npy``, sorted, less those in ``<root>/ignore_list.txt``."""
    ignored = set(_name_list(Path(root) / "ignore_list.txt"))
    return sorted(p.stem for p in (Path(root) / "motions_processed" / "person1").glob("*.npy") if p.stem not in ignored)


def test_names(root: str | os.PathLike) -> tuple[str, ...]:
    """InterHuman's own held-out clips, ``<root>/test.txt`` (empty when it is absent)."""
    return tuple(_name_list(Path(root) / "test.txt"))
