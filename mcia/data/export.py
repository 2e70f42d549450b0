"""One person in the 22-joint SMPL layout as a BVH file (opens in Blender), from positions alone.

Skeleton: joint names ``SMPL_JOINT_NAMES``, the SMPL tree, the root with 6 channels
(``Xposition Yposition Zposition Zrotation Yrotation Xrotation``) and every other joint 3
(``Zrotation Yrotation Xrotation``), an End Site on each leaf (head, toes, wrists). Units are
metres, y-up, facing +z with the left side at +x.

Rest pose (the OFFSETs): each bone points along a fixed T-pose direction (``REST_DIRECTIONS``)
with the person's median bone length. The children of a joint with several children (pelvis:
hips and spine1; spine3: neck and collars) keep their measured configuration relative to
each other: a generalized-Procrustes mean over frames, turned as a whole to best match the
T-pose directions. Without that, no rotation of the pelvis could hit both hips and the spine.

Rotations are solved from the positions, per frame, parents first: a joint with one child
turns by the minimal rotation (relative to its parent's frame) that carries its rest child
offset onto the actual bone; a joint with several children takes the best-fit (Kabsch/SVD)
rotation of its rest child offsets onto the actual bones; a leaf keeps its parent's rotation.
Reading the file back (``bvh.read_bvh`` + ``bvh.forward_kinematics``) reproduces the given
positions exactly (to the 6 decimals written, ~1e-6 m) when bone lengths are constant and
the multi-child configurations are rigid, as in the CMU loader's output. Otherwise bones are
drawn at their median length and the error is the bone-length deviation, accumulated along
each chain (the shape is right, the lengths are the median ones).

Also here: ``partners.json``, who dances with whom in each clip of a scene (:func:`partner_table`).
"""

from __future__ import annotations

import json
import os

import numpy as np

from mcia.data import bvh
from mcia.data.skeleton import FPS, NUM_JOINTS, SMPL_JOINT_NAMES, SMPL_PARENTS, children

ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Yrotation", "Xrotation")
JOINT_ORDER = "ZYX"
JOINT_CHANNELS = tuple(f"{axis}rotation" for axis in JOINT_ORDER)


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


# Direction of the bone parent -> joint in the T-pose rest (joint 0 has no bone).
REST_DIRECTIONS = np.stack(
    [
        np.zeros(3),
        _unit([0.55, -0.83, 0.0]), _unit([-0.55, -0.83, 0.0]),  # hips
        _unit([0.0, 1.0, 0.0]),  # spine1
        _unit([0.0, -1.0, 0.0]), _unit([0.0, -1.0, 0.0]),  # knees
        _unit([0.0, 1.0, 0.0]),  # spine2
        _unit([0.0, -1.0, 0.0]), _unit([0.0, -1.0, 0.0]),  # ankles
        _unit([0.0, 1.0, 0.0]),  # spine3
        _unit([0.0, -0.3, 1.0]), _unit([0.0, -0.3, 1.0]),  # toes
        _unit([0.0, 1.0, 0.0]),  # neck
        _unit([0.6, 0.8, 0.0]), _unit([-0.6, 0.8, 0.0]),  # collars
        _unit([0.0, 1.0, 0.0]),  # head
        _unit([1.0, 0.2, 0.0]), _unit([-1.0, 0.2, 0.0]),  # shoulders
        _unit([1.0, 0.0, 0.0]), _unit([-1.0, 0.0, 0.0]),  # elbows
        _unit([1.0, 0.0, 0.0]), _unit([-1.0, 0.0, 0.0]),  # wrists
    ]
)
# End Site offsets on the leaves (metres): a short bone along the leaf's own rest direction.
LEAF_END_LENGTH = {15: 0.12, 10: 0.05, 11: 0.05, 20: 0.08, 21: 0.08}

CHILDREN = tuple(children(j) for j in range(NUM_JOINTS))


def kabsch(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Best-fit rotations R with ``R @ source[i] ≈ target[i]``: ``[..., n, 3]`` x2 -> ``[..., 3, 3]``."""
    H = np.einsum("...ni,...nj->...ij", source, target)
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.swapaxes(Vt, -1, -2) @ np.swapaxes(U, -1, -2)))
    d = np.where(d == 0, 1.0, d)
    D = np.broadcast_to(np.eye(3), H.shape).copy()
    D[..., 2, 2] = d
    return np.swapaxes(Vt, -1, -2) @ D @ np.swapaxes(U, -1, -2)


def minimal_rotation(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Smallest rotations taking direction ``u`` to direction ``v``: ``[..., 3]`` x2 -> ``[..., 3, 3]``.

    A zero-length ``v`` gives the identity; opposite directions turn 180 deg about an axis
    perpendicular to ``u``.
    """
    u = np.broadcast_to(u, np.broadcast_shapes(np.shape(u), np.shape(v)))
    nu = np.linalg.norm(u, axis=-1, keepdims=True)
    nv = np.linalg.norm(v, axis=-1, keepdims=True)
    degenerate = (nv[..., 0] < 1e-12) | (nu[..., 0] < 1e-12)
    u = u / np.where(nu < 1e-12, 1.0, nu)
    v = v / np.where(nv < 1e-12, 1.0, nv)
    k = np.cross(u, v)
    c = np.sum(u * v, axis=-1)
    K = np.zeros(k.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -k[..., 2], k[..., 1], -k[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = k[..., 2], -k[..., 1], k[..., 0]
    opposite = c < -1.0 + 1e-9
    scale = 1.0 / np.where(opposite, 1.0, 1.0 + c)
    R = np.eye(3) + K + (K @ K) * scale[..., None, None]
    if np.any(opposite):
        # Any axis perpendicular to u: cross with the coordinate axis least aligned with u.
        helper = np.eye(3)[np.argmin(np.abs(u), axis=-1)]
        axis = np.cross(u, helper)
        axis = axis / np.linalg.norm(axis, axis=-1, keepdims=True)
        flip = 2.0 * axis[..., :, None] * axis[..., None, :] - np.eye(3)
        R = np.where(opposite[..., None, None], flip, R)
    return np.where(degenerate[..., None, None], np.eye(3), R)


def _procrustes_mean(bones: np.ndarray, iterations: int = 3) -> np.ndarray:
    """Rigid mean configuration of ``bones [F, n, 3]`` up to rotation, ``[n, 3]``."""
    template = np.median(bones, axis=0)
    for _ in range(iterations):
        R = kabsch(bones, np.broadcast_to(template, bones.shape))  # frame -> template
        aligned = np.einsum("fab,fnb->fna", R, bones)
        template = np.median(aligned, axis=0)
    return template


def rest_offsets(positions: np.ndarray) -> np.ndarray:
    """OFFSETs of the SMPL skeleton for one person, ``[F, 22, 3] -> [22, 3]`` (joint 0: zero)."""
    bones = positions[:, 1:] - positions[:, SMPL_PARENTS[1:]]
    lengths = np.median(np.linalg.norm(bones, axis=-1), axis=0)  # [21]
    offsets = np.zeros((NUM_JOINTS, 3))
    offsets[1:] = REST_DIRECTIONS[1:] * lengths[:, None]
    for joint, kids in enumerate(CHILDREN):
        if len(kids) < 2:
            continue
        kids = list(kids)
        measured = _procrustes_mean(positions[:, kids] - positions[:, joint : joint + 1])
        turn = kabsch(measured, offsets[kids])  # measured shape, turned towards the T-pose
        offsets[kids] = measured @ turn.T
    return offsets


def solve_local_rotations(positions: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Local rotations ``[F, 22, 3, 3]`` whose FK over ``offsets`` follows ``positions [F, 22, 3]``.

    Joint 0's entry is its world rotation; the others are relative to the SMPL parent.
    """
    frames = positions.shape[0]
    world = np.empty((frames, NUM_JOINTS, 3, 3))
    local = np.empty((frames, NUM_JOINTS, 3, 3))
    for joint in range(NUM_JOINTS):
        parent = int(SMPL_PARENTS[joint])
        parent_world = np.broadcast_to(np.eye(3), (frames, 3, 3)) if parent < 0 else world[:, parent]
        kids = list(CHILDREN[joint])
        if not kids:
            local[:, joint] = np.eye(3)
        else:
            bones = positions[:, kids] - positions[:, joint : joint + 1]  # [F, n, 3] world
            bones_in_parent = np.einsum("fba,fnb->fna", parent_world, bones)  # parent_world^T @ bone
            if len(kids) == 1:
                local[:, joint] = minimal_rotation(offsets[kids[0]], bones_in_parent[:, 0])
            else:
                local[:, joint] = kabsch(np.broadcast_to(offsets[kids], bones.shape), bones_in_parent)
        world[:, joint] = parent_world @ local[:, joint]
    return local


def smpl_skeleton(offsets: np.ndarray) -> bvh.BvhSkeleton:
    """The 22-joint SMPL BVH skeleton with the given OFFSETs ``[22, 3]``."""
    end_sites = tuple(
        (leaf, REST_DIRECTIONS[leaf] * length) for leaf, length in sorted(LEAF_END_LENGTH.items())
    )
    return bvh.BvhSkeleton(
        names=SMPL_JOINT_NAMES,
        parents=SMPL_PARENTS.astype(np.int64),
        offsets=np.asarray(offsets, dtype=np.float64),
        channels=(ROOT_CHANNELS,) + (JOINT_CHANNELS,) * (NUM_JOINTS - 1),
        end_sites=end_sites,
    )


def positions_to_bvh(positions: np.ndarray, fps: float = FPS) -> bvh.Bvh:
    """One person's joint positions ``[F, 22, 3]`` (metres) as BVH skeleton + motion."""
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 3 or positions.shape[1:] != (NUM_JOINTS, 3) or positions.shape[0] < 1:
        raise ValueError(f"positions must be [frames, {NUM_JOINTS}, 3], got {positions.shape}")
    if not np.isfinite(positions).all():
        raise ValueError("positions have non-finite values")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    offsets = rest_offsets(positions)
    local = solve_local_rotations(positions, offsets)
    root_angles = bvh.matrix_to_euler(local[:, 0], "".join(c[0] for c in ROOT_CHANNELS[3:]))
    joint_angles = bvh.matrix_to_euler(local[:, 1:], JOINT_ORDER)  # [F, 21, 3]
    motion = np.concatenate(
        [positions[:, 0] - offsets[0], root_angles, joint_angles.reshape(positions.shape[0], -1)], axis=1
    )
    return bvh.Bvh(skeleton=smpl_skeleton(offsets), motion=motion, frame_time=1.0 / fps)


def write_smpl_bvh(
    path: str | os.PathLike,
    positions: np.ndarray,
    rotations: np.ndarray | None = None,
    fps: float = FPS,
) -> None:
    """Write one person ``positions [F, 22, 3]`` (metres, y-up) as a BVH file.

    ``rotations [F, 22, 3, 3]`` is accepted for symmetry with the loaders and ignored: the
    joint rotations are solved from the positions (see the module docstring), so generated
    and positions-only motion export the same way.
    """
    if rotations is not None and np.shape(rotations)[-2:] != (3, 3):
        raise ValueError(f"rotations must be [frames, {NUM_JOINTS}, 3, 3], got {np.shape(rotations)}")
    data = positions_to_bvh(positions, fps)
    bvh.write_bvh(path, data.skeleton, data.motion, data.frame_time)


def partner_table(partners: np.ndarray, frames_per_clip: int, fps: float = FPS) -> dict:
    """Who dances with whom, per clip, as a JSON-ready dict (``partners.json``).

    partners ``[clips, C]``: each character's partner index during the clip, -1 for none.
    Each clip lists its frames (``first_frame``/``last_frame``, inclusive, at ``fps``), its
    ``pairs`` (lower index first), the characters ``alone``, and the pairs ``formed`` there
    that did not dance together in the clip before.
    """
    partners = np.asarray(partners)
    if partners.ndim != 2 or partners.shape[0] < 1:
        raise ValueError(f"partners must be [clips, characters], got {partners.shape}")
    C = partners.shape[1]
    if ((partners < -1) | (partners >= C)).any():
        raise ValueError(f"partners must hold -1 or a character index below {C}")
    idx = np.arange(C)
    mutual = np.where(partners >= 0, partners[np.arange(len(partners))[:, None], np.maximum(partners, 0)] == idx, True)
    if not mutual.all():
        k, c = np.argwhere(~mutual)[0]
        raise ValueError(f"partners: clip {k}: character {c} names {partners[k, c]}, who does not name it back")
    clips, before = [], set()
    for k, row in enumerate(partners):
        pairs = [[int(a), int(b)] for a, b in enumerate(row) if b > a]
        now = {tuple(p) for p in pairs}
        clips.append({"clip": k, "first_frame": k * frames_per_clip, "last_frame": (k + 1) * frames_per_clip - 1,
                      "pairs": pairs, "alone": [int(a) for a in np.nonzero(row < 0)[0]],
                      "formed": [list(p) for p in sorted(now - before)] if k else []})
        before = now
    return {"fps": float(fps), "frames_per_clip": int(frames_per_clip), "characters": int(C),
            "frames": int(len(partners) * frames_per_clip), "clips": clips}


def write_partners_json(path: str | os.PathLike, partners: np.ndarray, frames_per_clip: int, fps: float = FPS) -> None:
    """Write :func:`partner_table` as JSON."""
    with open(path, "w") as f:
        json.dump(partner_table(partners, frames_per_clip, fps), f, indent=1)
