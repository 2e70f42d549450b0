"""BVH in and out (numpy): parse any BVH, forward kinematics, Euler angles, write.

A BVH file is a HIERARCHY (ROOT / JOINT / End Site blocks with OFFSET and CHANNELS) followed by
a MOTION block (``Frames:``, ``Frame Time:``, one row of channel values per frame). Conventions
used throughout, which are the usual ones of BVH readers (Blender, MotionBuilder):

- Angles are degrees. A joint's rotation channels are applied in the order written:
  channels ``Zrotation Xrotation Yrotation`` give ``R = Rz @ Rx @ Ry``.
- A joint's position channels add to its OFFSET (the root's OFFSET is usually zero).
- World transforms: ``W[j] = W[parent] @ R_local[j]``,
  ``P[j] = P[parent] + W[parent] @ (offset[j] + position_channels[j])``.

Malformed input raises ``ValueError("<file>:<line>: <problem>")`` with the 1-based line.
"""

from __future__ import annotations

import dataclasses
import io
import math
import os
from pathlib import Path

import numpy as np

POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
_CHANNEL_BY_LOWER = {c.lower(): c for c in POSITION_CHANNELS + ROTATION_CHANNELS}
_AXIS_INDEX = {"X": 0, "Y": 1, "Z": 2}


@dataclasses.dataclass(frozen=True, eq=False)
class BvhSkeleton:
    """The HIERARCHY of a BVH file. Joints are in file (depth-first) order, so parents[j] < j.

    names: joint names, ``[J]``. parents: parent index per joint, -1 for the root, ``[J]``.
    offsets: ``[J, 3]`` in file units. channels: per joint, its channel names in file order.
    end_sites: ``(parent joint index, offset [3])`` per End Site, in file order.
    """

    names: tuple[str, ...]
    parents: np.ndarray
    offsets: np.ndarray
    channels: tuple[tuple[str, ...], ...]
    end_sites: tuple[tuple[int, np.ndarray], ...]

    @property
    def num_joints(self) -> int:
        return len(self.names)

    @property
    def num_channels(self) -> int:
        return sum(len(c) for c in self.channels)

    def channel_start(self) -> np.ndarray:
        """Column of each joint's first channel in a motion row, ``[J]``."""
        counts = np.array([len(c) for c in self.channels], dtype=np.int64)
        return np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def scaled(self, factor: float) -> "BvhSkeleton":
        """The same skeleton with every OFFSET (joints and End Sites) multiplied by ``factor``."""
        return dataclasses.replace(
            self,
            offsets=self.offsets * factor,
            end_sites=tuple((p, o * factor) for p, o in self.end_sites),
        )


@dataclasses.dataclass(frozen=True, eq=False)
class Bvh:
    """A parsed BVH file: skeleton, ``motion [frames, channels]`` float64, seconds per frame."""

    skeleton: BvhSkeleton
    motion: np.ndarray
    frame_time: float

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time


# ----------------------------------------------------------------------------------------------
# Parsing


class _Tokens:
    """Whitespace tokens of the HIERARCHY with their 1-based line numbers."""

    def __init__(self, lines: list[str], source: str, end_line: int):
        self.items: list[tuple[str, int]] = []
        for number, line in enumerate(lines, start=1):
            for tok in line.replace("{", " { ").replace("}", " } ").split():
                self.items.append((tok, number))
        self.pos = 0
        self.source = source
        self.end_line = end_line

    def error(self, line: int, message: str) -> ValueError:
        return ValueError(f"{self.source}:{line}: {message}")

    def peek(self) -> tuple[str, int]:
        if self.pos >= len(self.items):
            raise self.error(self.end_line, "unexpected end of HIERARCHY (truncated file or missing '}')")
        return self.items[self.pos]

    def next(self) -> tuple[str, int]:
        item = self.peek()
        self.pos += 1
        return item

    def expect(self, word: str) -> int:
        tok, line = self.next()
        if tok != word:
            raise self.error(line, f"expected '{word}', got '{tok}'")
        return line

    def name_until_brace(self, keyword_line: int) -> str:
        """Joint name: the remaining tokens of the keyword's line (names may contain spaces)."""
        parts = []
        while self.pos < len(self.items):
            tok, line = self.items[self.pos]
            if line != keyword_line or tok == "{":
                break
            parts.append(tok)
            self.pos += 1
        if not parts:
            raise self.error(keyword_line, "joint without a name")
        return " ".join(parts)

    def number(self, what: str) -> float:
        tok, line = self.next()
        try:
            value = float(tok)
        except ValueError:
            raise self.error(line, f"{what}: '{tok}' is not a number") from None
        if not math.isfinite(value):
            raise self.error(line, f"{what}: non-finite value '{tok}'")
        return value


def _parse_channels(tokens: _Tokens, name: str) -> tuple[str, ...]:
    """A joint's ``CHANNELS n c1 .. cn`` line when one is next (else no channels)."""
    tok, _ = tokens.peek()
    if tok != "CHANNELS":
        return ()
    tokens.next()
    count_tok, count_line = tokens.next()
    if not count_tok.isdigit():
        raise tokens.error(count_line, f"CHANNELS count '{count_tok}' is not an integer")
    chans = []
    for _ in range(int(count_tok)):
        ctok, cline = tokens.next()
        canonical = _CHANNEL_BY_LOWER.get(ctok.lower())
        if canonical is None:
            raise tokens.error(cline, f"unknown channel '{ctok}' of joint '{name}'")
        chans.append(canonical)
    if len(set(chans)) != len(chans):
        raise tokens.error(count_line, f"repeated channel in joint '{name}': {chans}")
    return tuple(chans)


def _parse_hierarchy(tokens: _Tokens) -> BvhSkeleton:
    names: list[str] = []
    parents: list[int] = []
    offsets: list[np.ndarray] = []
    channels: list[tuple[str, ...]] = []
    end_sites: list[tuple[int, np.ndarray]] = []

    def offset() -> np.ndarray:
        tokens.expect("OFFSET")
        return np.array([tokens.number("OFFSET") for _ in range(3)], dtype=np.float64)

    def joint_body(parent: int, name: str) -> None:
        """Parse ``{ OFFSET .. CHANNELS .. children }`` for joint ``name`` (the '{' is next)."""
        tokens.expect("{")
        index = len(names)
        names.append(name)
        parents.append(parent)
        offsets.append(offset())
        channels.append(_parse_channels(tokens, name))
        while True:
            tok, line = tokens.next()
            if tok == "}":
                return
            if tok == "JOINT":
                joint_body(index, tokens.name_until_brace(line))
            elif tok == "End":
                site_tok, site_line = tokens.next()
                if site_tok != "Site":
                    raise tokens.error(site_line, f"expected 'Site' after 'End', got '{site_tok}'")
                tokens.expect("{")
                end_sites.append((index, offset()))
                tokens.expect("}")
            else:
                raise tokens.error(line, f"unknown keyword '{tok}' in joint '{name}'")

    tokens.expect("HIERARCHY")
    tok, line = tokens.next()
    if tok != "ROOT":
        raise tokens.error(line, f"expected 'ROOT', got '{tok}'")
    joint_body(-1, tokens.name_until_brace(line))
    if tokens.pos < len(tokens.items):
        tok, line = tokens.items[tokens.pos]
        if tok == "ROOT":
            raise tokens.error(line, "more than one ROOT is not supported")
        raise tokens.error(line, f"unknown keyword '{tok}' after the ROOT joint")
    if len(set(names)) != len(names):
        raise tokens.error(1, "joint names are not unique")
    return BvhSkeleton(
        names=tuple(names),
        parents=np.array(parents, dtype=np.int64),
        offsets=np.stack(offsets),
        channels=tuple(channels),
        end_sites=tuple(end_sites),
    )


def _header_value(line: str, key: str, source: str, number: int) -> str:
    stripped = line.strip()
    if not stripped.lower().startswith(key.lower()):
        raise ValueError(f"{source}:{number}: expected '{key}', got '{stripped[:40]}'")
    return stripped[len(key):].strip()


def _parse_motion_header(lines: list[str], first: int, source: str) -> tuple[int, float, int]:
    """``Frames:`` and ``Frame Time:`` (blank lines between them skipped) from ``lines[first]``
    on. -> (frame count, frame time, index of the line after the header)."""
    header: list[tuple[str, int]] = []
    i = first
    while len(header) < 2:
        if i >= len(lines):
            raise ValueError(f"{source}:{len(lines)}: file ends inside the MOTION header")
        if lines[i].strip():
            header.append((lines[i], i + 1))
        i += 1
    (frames_line, frames_no), (time_line, time_no) = header
    frames_text = _header_value(frames_line, "Frames:", source, frames_no)
    try:
        num_frames = int(frames_text)
    except ValueError:
        raise ValueError(f"{source}:{frames_no}: frame count '{frames_text}' is not an integer") from None
    if num_frames < 0:
        raise ValueError(f"{source}:{frames_no}: negative frame count {num_frames}")
    time_text = _header_value(time_line, "Frame Time:", source, time_no)
    try:
        frame_time = float(time_text)
    except ValueError:
        raise ValueError(f"{source}:{time_no}: frame time '{time_text}' is not a number") from None
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise ValueError(f"{source}:{time_no}: frame time must be positive and finite, got {time_text}")
    return num_frames, frame_time, i


def _parse_motion(lines: list[str], first: int, num_channels: int, source: str) -> tuple[np.ndarray, float]:
    """Parse ``Frames:``, ``Frame Time:`` and the rows; ``lines[first]`` follows ``MOTION``."""
    end_line = len(lines)
    num_frames, frame_time, i = _parse_motion_header(lines, first, source)
    row_tokens: list[list[str]] = []
    row_lines: list[int] = []
    for j in range(i, len(lines)):
        toks = lines[j].split()
        if not toks:
            continue
        if len(row_tokens) == num_frames:
            raise ValueError(f"{source}:{j + 1}: more motion rows than 'Frames: {num_frames}'")
        if len(toks) != num_channels:
            raise ValueError(f"{source}:{j + 1}: expected {num_channels} values, got {len(toks)}")
        row_tokens.append(toks)
        row_lines.append(j + 1)
    if len(row_tokens) < num_frames:
        raise ValueError(
            f"{source}:{end_line}: file ends after {len(row_tokens)} of {num_frames} frames (truncated)"
        )
    flat = [tok for toks in row_tokens for tok in toks]
    try:
        motion = np.array(flat, dtype=np.float64).reshape(num_frames, num_channels)
    except ValueError:
        # Slow path, only on error: find the offending token.
        for toks, number in zip(row_tokens, row_lines):
            for tok in toks:
                try:
                    float(tok)
                except ValueError:
                    raise ValueError(f"{source}:{number}: '{tok}' is not a number") from None
        raise
    finite = np.isfinite(motion)
    if not finite.all():
        row, col = np.argwhere(~finite)[0]
        raise ValueError(
            f"{source}:{row_lines[row]}: non-finite value {motion[row, col]} in channel {col}"
        )
    return motion, frame_time


def parse_bvh(text: str, source: str = "<string>") -> Bvh:
    """Parse the text of a BVH file. ``source`` names the file in error messages."""
    lines = text.splitlines()
    motion_index = None
    for number, line in enumerate(lines):
        if line.strip() == "MOTION":
            motion_index = number
            break
    hierarchy_lines = lines if motion_index is None else lines[:motion_index]
    tokens = _Tokens(hierarchy_lines, source, end_line=max(len(hierarchy_lines), 1))
    skeleton = _parse_hierarchy(tokens)
    if motion_index is None:
        raise ValueError(f"{source}:{len(lines)}: no MOTION block (truncated file)")
    motion, frame_time = _parse_motion(lines, motion_index + 1, skeleton.num_channels, source)
    return Bvh(skeleton=skeleton, motion=motion, frame_time=frame_time)


def read_bvh(path: str | os.PathLike) -> Bvh:
    """Read a BVH file; errors name the file (its base name) and the line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as err:
        raise ValueError(f"{path}: cannot read BVH file: {err}") from None
    return parse_bvh(text, source=path.name)


# ----------------------------------------------------------------------------------------------
# Rotations


def _axis_rotation(angle_rad: np.ndarray, axis: int) -> np.ndarray:
    """Rotation matrices about one coordinate axis, ``[...] -> [..., 3, 3]``."""
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    one, zero = np.ones_like(c), np.zeros_like(c)
    if axis == 0:
        rows = [[one, zero, zero], [zero, c, -s], [zero, s, c]]
    elif axis == 1:
        rows = [[c, zero, s], [zero, one, zero], [-s, zero, c]]
    else:
        rows = [[c, -s, zero], [s, c, zero], [zero, zero, one]]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def _check_order(order: str, allow_short: bool) -> list[int]:
    axes = [_AXIS_INDEX.get(a) for a in order.upper()]
    if any(a is None for a in axes) or (not allow_short and len(axes) != 3):
        raise ValueError(f"Euler order must be {'' if allow_short else '3 '}letters of X/Y/Z, got '{order}'")
    return axes  # type: ignore[return-value]


def euler_to_matrix(angles_deg: np.ndarray, order: str) -> np.ndarray:
    """Euler angles (degrees) to rotation matrices: ``[..., n] -> [..., 3, 3]``.

    ``angles_deg[..., i]`` is the angle about axis ``order[i]`` and
    ``R = R_order[0] @ R_order[1] @ ...`` (BVH: channels in file order). ``n = len(order)``;
    any length, including 0 (identity), is allowed.
    """
    axes = _check_order(order, allow_short=True)
    angles = np.asarray(angles_deg, dtype=np.float64)
    if angles.shape[-1:] != (len(axes),):
        raise ValueError(f"euler_to_matrix: angles of shape {angles.shape} do not fit order '{order}'")
    result = np.broadcast_to(np.eye(3), angles.shape[:-1] + (3, 3)).copy()
    radians = np.deg2rad(angles)
    for i, axis in enumerate(axes):
        result = result @ _axis_rotation(radians[..., i], axis)
    return result


def matrix_to_euler(rotations: np.ndarray, order: str) -> np.ndarray:
    """Rotation matrices to Euler angles in degrees, ``[..., 3, 3] -> [..., 3]``.

    Inverse of ``euler_to_matrix`` for Tait–Bryan orders (three distinct axes, e.g. "ZXY").
    The middle angle lies in [-90, 90]. At gimbal lock (|middle| = 90 deg) the last angle is
    set to 0 and the first absorbs the remaining rotation, so ``euler_to_matrix`` of the result
    still reproduces the matrix.
    """
    axes = _check_order(order, allow_short=False)
    i, j, k = axes
    if len(set(axes)) != 3:
        raise ValueError(f"matrix_to_euler supports Tait-Bryan orders (distinct axes), got '{order}'")
    R = np.asarray(rotations, dtype=np.float64)
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"matrix_to_euler: expected [..., 3, 3], got {R.shape}")
    # +1 for cyclic orders (XYZ, YZX, ZXY), -1 for the others.
    sign = 1.0 if (j - i) % 3 == 1 else -1.0
    cos_b = np.hypot(R[..., i, i], R[..., i, j])
    b = np.arctan2(sign * R[..., i, k], cos_b)
    a = np.arctan2(-sign * R[..., j, k], R[..., k, k])
    c = np.arctan2(-sign * R[..., i, j], R[..., i, i])
    locked = cos_b < 1e-9
    if np.any(locked):
        a = np.where(locked, np.arctan2(sign * R[..., k, j], R[..., j, j]), a)
        c = np.where(locked, 0.0, c)
    return np.rad2deg(np.stack([a, b, c], axis=-1))


# ----------------------------------------------------------------------------------------------
# Forward kinematics


def _check_motion(skeleton: BvhSkeleton, motion: np.ndarray) -> np.ndarray:
    motion = np.asarray(motion, dtype=np.float64)
    if motion.ndim != 2 or motion.shape[1] != skeleton.num_channels:
        raise ValueError(
            f"motion must be [frames, {skeleton.num_channels}] for this skeleton, got {motion.shape}"
        )
    return motion


def local_rotations(skeleton: BvhSkeleton, motion: np.ndarray) -> np.ndarray:
    """Each joint's rotation relative to its parent, ``[F, C] -> [F, J, 3, 3]``."""
    motion = _check_motion(skeleton, motion)
    starts = skeleton.channel_start()
    out = np.empty((motion.shape[0], skeleton.num_joints, 3, 3))
    # Joints sharing one rotation-channel order are converted together.
    groups: dict[str, tuple[list[int], list[list[int]]]] = {}
    for joint, chans in enumerate(skeleton.channels):
        order = "".join(c[0] for c in chans if c in ROTATION_CHANNELS)
        cols = [int(starts[joint]) + n for n, c in enumerate(chans) if c in ROTATION_CHANNELS]
        joints, columns = groups.setdefault(order, ([], []))
        joints.append(joint)
        columns.append(cols)
    for order, (joints, columns) in groups.items():
        angles = motion[:, np.array(columns, dtype=np.int64).reshape(len(joints), len(order))]
        out[:, joints] = euler_to_matrix(angles, order)
    return out


def local_translations(skeleton: BvhSkeleton, motion: np.ndarray) -> np.ndarray:
    """Each joint's translation in its parent's frame (OFFSET plus position channels), ``[F, J, 3]``."""
    motion = _check_motion(skeleton, motion)
    starts = skeleton.channel_start()
    out = np.broadcast_to(skeleton.offsets, (motion.shape[0],) + skeleton.offsets.shape).copy()
    for joint, chans in enumerate(skeleton.channels):
        for n, c in enumerate(chans):
            if c in POSITION_CHANNELS:
                out[:, joint, _AXIS_INDEX[c[0]]] += motion[:, int(starts[joint]) + n]
    return out


def forward_kinematics_local(
    parents: np.ndarray, translations: np.ndarray, rotations: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World transforms from local ones.

    parents ``[J]`` (parents[j] < j), translations ``[F, J, 3]``, rotations ``[F, J, 3, 3]`` ->
    (world positions ``[F, J, 3]``, world rotations ``[F, J, 3, 3]``).
    """
    num_joints = len(parents)
    if translations.shape[1:] != (num_joints, 3) or rotations.shape[1:] != (num_joints, 3, 3):
        raise ValueError(
            f"forward_kinematics_local: translations {translations.shape} / rotations "
            f"{rotations.shape} do not fit {num_joints} joints"
        )
    positions = np.empty(translations.shape, dtype=np.float64)
    world = np.empty(rotations.shape, dtype=np.float64)
    for j in range(num_joints):
        p = int(parents[j])
        if p < 0:
            positions[:, j] = translations[:, j]
            world[:, j] = rotations[:, j]
        else:
            if p >= j:
                raise ValueError(f"forward_kinematics_local: parent {p} of joint {j} is not earlier")
            positions[:, j] = positions[:, p] + np.einsum("fab,fb->fa", world[:, p], translations[:, j])
            world[:, j] = world[:, p] @ rotations[:, j]
    return positions, world


def forward_kinematics(skeleton: BvhSkeleton, motion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World joint positions ``[F, J, 3]`` (file units) and rotations ``[F, J, 3, 3]``."""
    return forward_kinematics_local(
        skeleton.parents, local_translations(skeleton, motion), local_rotations(skeleton, motion)
    )


def end_site_positions(
    skeleton: BvhSkeleton, world_positions: np.ndarray, world_rotations: np.ndarray
) -> np.ndarray:
    """World positions of the End Sites, ``[F, E, 3]`` (E = len(skeleton.end_sites))."""
    if not skeleton.end_sites:
        return np.zeros((world_positions.shape[0], 0, 3))
    parents = np.array([p for p, _ in skeleton.end_sites], dtype=np.int64)
    offsets = np.stack([o for _, o in skeleton.end_sites])
    return world_positions[:, parents] + np.einsum("feab,eb->fea", world_rotations[:, parents], offsets)


# ----------------------------------------------------------------------------------------------
# Writing


def _format_vector(v: np.ndarray) -> str:
    return " ".join(f"{float(x):.6f}" for x in v)


def _children(skeleton: BvhSkeleton) -> list[list[int]]:
    children: list[list[int]] = [[] for _ in skeleton.names]
    for j, p in enumerate(skeleton.parents):
        if p >= 0:
            children[int(p)].append(j)
    return children


def _root(skeleton: BvhSkeleton) -> int:
    roots = [j for j, p in enumerate(skeleton.parents) if p < 0]
    if len(roots) != 1:
        raise ValueError(f"write_bvh: skeleton needs exactly one root, has {len(roots)}")
    return roots[0]


def file_order(skeleton: BvhSkeleton) -> list[int]:
    """Joint indices in the depth-first order a BVH file lists them (and its motion columns)."""
    children = _children(skeleton)
    order: list[int] = []
    stack = [_root(skeleton)]
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(children[j]))
    return order


def hierarchy_text(skeleton: BvhSkeleton) -> str:
    """The HIERARCHY block of ``skeleton`` as BVH text (tab-indented, joints in ``file_order``)."""
    children = _children(skeleton)
    sites: list[list[np.ndarray]] = [[] for _ in skeleton.names]
    for p, offset in skeleton.end_sites:
        sites[p].append(offset)
    out = ["HIERARCHY"]

    def emit(j: int, depth: int) -> None:
        pad = "\t" * depth
        keyword = "ROOT" if skeleton.parents[j] < 0 else "JOINT"
        out.append(f"{pad}{keyword} {skeleton.names[j]}")
        out.append(f"{pad}{{")
        out.append(f"{pad}\tOFFSET {_format_vector(skeleton.offsets[j])}")
        chans = skeleton.channels[j]
        out.append(f"{pad}\tCHANNELS {len(chans)}" + "".join(f" {c}" for c in chans))
        for child in children[j]:
            emit(child, depth + 1)
        for offset in sites[j]:
            out.append(f"{pad}\tEnd Site")
            out.append(f"{pad}\t{{")
            out.append(f"{pad}\t\tOFFSET {_format_vector(offset)}")
            out.append(f"{pad}\t}}")
        out.append(f"{pad}}}")

    emit(_root(skeleton), 0)
    return "\n".join(out) + "\n"


def write_bvh(
    path: str | os.PathLike, skeleton: BvhSkeleton, motion: np.ndarray, frame_time: float
) -> None:
    """Write ``skeleton`` and ``motion [F, C]`` (channel values, degrees) as a BVH file.

    A skeleton whose joints are not in depth-first order (e.g. the SMPL order) is written in
    ``file_order``, its motion columns permuted to match; reading it back gives that order.
    """
    motion = _check_motion(skeleton, motion)
    starts = skeleton.channel_start()
    columns = [int(starts[j]) + n for j in file_order(skeleton) for n in range(len(skeleton.channels[j]))]
    motion = motion[:, columns]
    if not np.isfinite(motion).all():
        raise ValueError("write_bvh: motion has non-finite values")
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise ValueError(f"write_bvh: frame_time must be positive, got {frame_time}")
    buffer = io.StringIO()
    buffer.write(hierarchy_text(skeleton))
    buffer.write(f"MOTION\nFrames: {motion.shape[0]}\nFrame Time: {frame_time:.10g}\n")
    # Avoid "-0.000000" noise: add 0.0 turns -0.0 into 0.0.
    np.savetxt(buffer, motion + 0.0, fmt="%.6f", delimiter=" ")
    Path(path).write_text(buffer.getvalue(), encoding="utf-8")
