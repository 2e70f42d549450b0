"""A whole scene as one glTF 2.0 binary file (``scene.glb``) that Blender imports at once.

Layout of the file:

- one node ``char_00``, ``char_01``, ... per real character, the armature (a glTF skin named
  the same), with the 22 SMPL joints below it (node names ``SMPL_JOINT_NAMES``, the SMPL tree);
- one rest skeleton shared by every character of the scene (``SceneMotion.rest_offsets``, the
  median bone of each joint over all characters and frames, in its parent's frame), rest
  rotations the identity;
- one animation ``scene``, linear keys at ``fps``: every joint's local rotation and local
  translation per frame, so that the joints' world positions are the given ones exactly
  (float32) even where the rotations the model predicts and its positions disagree a little;
- scene ``extras``: ``fps``, ``frames``, ``frames_per_clip``, ``partners`` (per clip, per
  character: the partner's character index or -1); each character node's ``extras``:
  ``character`` and ``partner_per_clip``. Blender turns extras into custom properties.

Units are metres, y-up, facing +z (glTF's own convention; Blender's importer turns it z-up).

Rotations: where the model predicts them (the 6D local rotations of joints 1..21 in its
features) they are used as they are; the pelvis's world rotation is not among the features and
is solved (:func:`fit_root_rotations`). Without predicted rotations (a positions-only source)
every joint's rotation is solved from the positions as for BVH export (``export.py``).

The writer is this module's own (a JSON chunk and one binary buffer, see ``pack_glb``): the
format needs nothing more, and no dependency is added for it.
"""

from __future__ import annotations

import json
import os
import struct
from pathlib import Path
from typing import NamedTuple

import numpy as np

from mcia.data import export
from mcia.data.cmu import matrix_to_quaternion
from mcia.data.skeleton import FPS, LEFT_HIP, LEFT_SHOULDER, NUM_JOINTS, RIGHT_HIP, RIGHT_SHOULDER, SMPL_JOINT_NAMES, SMPL_PARENTS

GLB_MAGIC = 0x46546C67  # "glTF"
CHUNK_JSON = 0x4E4F534A
CHUNK_BIN = 0x004E4942
FLOAT = 5126  # glTF componentType of float32


class SceneMotion(NamedTuple):
    """What the file animates, per character ``C`` and frame ``T``."""

    rest_offsets: np.ndarray  # [22, 3] rest translation of each joint in its parent's frame (joint 0: zero)
    rotations: np.ndarray  # [C, T, 22, 3, 3] local rotations (joint 0: world)
    translations: np.ndarray  # [C, T, 22, 3] local translations (joint 0: world pelvis position)


def rotations_from_6d(d6: np.ndarray) -> np.ndarray:
    """``[..., 6]`` (first two columns) -> ``[..., 3, 3]`` by Gram-Schmidt, as ``representation``."""
    d6 = np.asarray(d6, np.float64)
    b1 = d6[..., 0:3] / np.maximum(np.linalg.norm(d6[..., 0:3], axis=-1, keepdims=True), 1e-8)
    a2 = d6[..., 3:6] - np.sum(b1 * d6[..., 3:6], axis=-1, keepdims=True) * b1
    b2 = a2 / np.maximum(np.linalg.norm(a2, axis=-1, keepdims=True), 1e-8)
    return np.stack([b1, b2, np.cross(b1, b2)], axis=-1)


def world_rotations(local: np.ndarray) -> np.ndarray:
    """Chain ``local [..., 22, 3, 3]`` (joint 0: world) down the SMPL tree -> world ``[..., 22, 3, 3]``."""
    world = np.empty_like(local)
    world[..., 0, :, :] = local[..., 0, :, :]
    for j in range(1, NUM_JOINTS):
        world[..., j, :, :] = world[..., SMPL_PARENTS[j], :, :] @ local[..., j, :, :]
    return world


def local_translations(positions: np.ndarray, world: np.ndarray) -> np.ndarray:
    """Each joint's bone in its parent's frame, ``[..., 22, 3]``; joint 0 keeps its world position."""
    parents = SMPL_PARENTS[1:]
    bones = positions[..., 1:, :] - positions[..., parents, :]
    local = np.einsum("...jba,...jb->...ja", world[..., parents, :, :], bones)  # W_parent^T @ bone
    return np.concatenate([positions[..., :1, :], local], axis=-2)


def _facing_rotations(positions: np.ndarray) -> np.ndarray:
    """Upright rotations ``[..., 3, 3]`` turning +z to each body's facing (hips and shoulders)."""
    across = (positions[..., LEFT_HIP, :] - positions[..., RIGHT_HIP, :]
              + positions[..., LEFT_SHOULDER, :] - positions[..., RIGHT_SHOULDER, :])
    # Facing = across x up (left at +x when facing +z); yaw is measured from +z towards +x.
    yaw = np.arctan2(-across[..., 2], across[..., 0])
    c, s, z, o = np.cos(yaw), np.sin(yaw), np.zeros_like(yaw), np.ones_like(yaw)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def fit_root_rotations(positions: np.ndarray, joint_rotations: np.ndarray, iterations: int = 6
                       ) -> tuple[np.ndarray, np.ndarray]:
    """The pelvis's world rotation that the predicted local rotations of joints 1..21 hang from.

    positions ``[C, T, 22, 3]``, joint_rotations ``[C, T, 21, 3, 3]`` -> ``(root [C, T, 3, 3],
    rest_offsets [22, 3])``. Alternates two least-squares steps, starting from each body's
    upright facing: the shared rest bones given the roots (median over characters and frames),
    then each frame's root as the best-fit (Kabsch) rotation of the whole body, built in the
    pelvis frame from those bones and the predicted rotations, onto the actual one.
    """
    root = _facing_rotations(positions)
    eye = np.broadcast_to(np.eye(3), root.shape)
    rel = positions - positions[..., :1, :]
    for _ in range(iterations):
        world = world_rotations(np.concatenate([root[..., None, :, :], joint_rotations], axis=-3))
        offsets = np.median(local_translations(positions, world)[..., 1:, :].reshape(-1, NUM_JOINTS - 1, 3), axis=0)
        body = _forward(np.concatenate([eye[..., None, :, :], joint_rotations], axis=-3), offsets)
        root = export.kabsch(body, rel)
    return root, np.concatenate([np.zeros((1, 3)), offsets])


def _forward(local: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Joint positions ``[..., 22, 3]`` relative to the pelvis from local rotations and bones ``[21, 3]``."""
    world = world_rotations(local)
    out = np.zeros(local.shape[:-2] + (3,))
    for j in range(1, NUM_JOINTS):
        p = SMPL_PARENTS[j]
        out[..., j, :] = out[..., p, :] + world[..., p, :, :] @ offsets[j - 1]
    return out


def aim_rotations(positions: np.ndarray, joint_rotations: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """The predicted rotations, each turned by the least swing that aims its bone at the child.

    positions ``[..., 22, 3]``, joint_rotations ``[..., 21, 3, 3]`` (joints 1..21, local),
    offsets ``[22, 3]`` -> local rotations ``[..., 22, 3, 3]`` (joint 0: world). Parents first:
    a joint with one child keeps the twist about its bone that the model predicts (positions
    cannot tell it) and takes the swing from the positions; a joint with several children
    (pelvis, spine3) is fixed by them (Kabsch); a leaf keeps its predicted local rotation.
    The model's positions and rotations disagree by a few centimetres a bone (its two outputs
    are not tied together), and the positions are what the metrics and the other files show.
    """
    shape = positions.shape[:-2]
    world = np.empty(shape + (NUM_JOINTS, 3, 3))
    local = np.empty(shape + (NUM_JOINTS, 3, 3))
    for j in range(NUM_JOINTS):
        parent = int(SMPL_PARENTS[j])
        parent_world = np.broadcast_to(np.eye(3), shape + (3, 3)) if parent < 0 else world[..., parent, :, :]
        kids = list(export.CHILDREN[j])
        bones = positions[..., kids, :] - positions[..., j : j + 1, :]  # [..., n, 3] world
        if len(kids) > 1:
            world[..., j, :, :] = export.kabsch(np.broadcast_to(offsets[kids], bones.shape), bones)
        else:
            predicted = parent_world @ joint_rotations[..., j - 1, :, :]
            if kids:
                aimed = np.einsum("...ab,b->...a", predicted, offsets[kids[0]])
                predicted = export.minimal_rotation(aimed, bones[..., 0, :]) @ predicted
            world[..., j, :, :] = predicted
        local[..., j, :, :] = np.swapaxes(parent_world, -1, -2) @ world[..., j, :, :]
    return local


def scene_motion(positions: np.ndarray, joint_rotations: np.ndarray | None = None) -> SceneMotion:
    """Rest skeleton and animation of a scene.

    positions ``[C, T, 22, 3]`` world (metres, y-up); joint_rotations ``[C, T, 21, 3, 3]`` (the
    model's local rotations of joints 1..21) or None to solve every rotation from the positions.
    """
    positions = np.asarray(positions, np.float64)
    if positions.ndim != 4 or positions.shape[2:] != (NUM_JOINTS, 3) or min(positions.shape[:2]) < 1:
        raise ValueError(f"positions must be [characters, frames, {NUM_JOINTS}, 3], got {positions.shape}")
    if not np.isfinite(positions).all():
        raise ValueError("positions have non-finite values")
    C, T = positions.shape[:2]
    if joint_rotations is None:
        offsets = export.rest_offsets(positions.reshape(C * T, NUM_JOINTS, 3))
        local = export.solve_local_rotations(positions.reshape(C * T, NUM_JOINTS, 3), offsets)
        local = local.reshape(C, T, NUM_JOINTS, 3, 3)
    else:
        joint_rotations = np.asarray(joint_rotations, np.float64)
        if joint_rotations.shape != (C, T, NUM_JOINTS - 1, 3, 3):
            raise ValueError(f"joint_rotations must be [{C}, {T}, {NUM_JOINTS - 1}, 3, 3] to match positions "
                             f"{positions.shape}, got {joint_rotations.shape}")
        if not np.isfinite(joint_rotations).all():
            raise ValueError("joint_rotations have non-finite values")
        _, offsets = fit_root_rotations(positions, joint_rotations)
        local = aim_rotations(positions, joint_rotations, offsets)
    translations = local_translations(positions, world_rotations(local))
    return SceneMotion(rest_offsets=offsets, rotations=local, translations=translations)


# --------------------------------------------------------------------------- file


class _Buffer:
    """One binary buffer with a view and accessor per array (4-byte aligned, as glTF asks)."""

    def __init__(self):
        self.data = bytearray()
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def add(self, array: np.ndarray, kind: str, minmax: bool = False) -> int:
        array = np.ascontiguousarray(array, dtype="<f4")
        offset = len(self.data)
        self.data += array.tobytes()
        self.data += b"\0" * (-len(self.data) % 4)
        self.views.append({"buffer": 0, "byteOffset": offset, "byteLength": array.nbytes})
        accessor = {"bufferView": len(self.views) - 1, "componentType": FLOAT, "count": int(array.shape[0]),
                    "type": kind}
        if minmax:  # required on animation inputs
            accessor["min"] = [float(v) for v in np.atleast_1d(array.min(axis=0))]
            accessor["max"] = [float(v) for v in np.atleast_1d(array.max(axis=0))]
        self.accessors.append(accessor)
        return len(self.accessors) - 1


def scene_gltf(motion: SceneMotion, partners: np.ndarray | None = None, frames_per_clip: int | None = None,
               fps: float = FPS) -> tuple[dict, bytes]:
    """The glTF document (JSON dict, without ``buffers``) and its binary buffer for ``motion``.

    partners ``[clips, C]`` (partner index or -1 per clip); frames_per_clip: the clip length.
    """
    C, T = motion.rotations.shape[:2]
    buf = _Buffer()
    nodes: list[dict] = []
    skins: list[dict] = []
    channels: list[dict] = []
    samplers: list[dict] = []
    times = buf.add(np.arange(T, dtype=np.float64) / fps, "SCALAR", minmax=True)
    quats = matrix_to_quaternion(motion.rotations)[..., [1, 2, 3, 0]]  # (w, x, y, z) -> glTF's (x, y, z, w)
    # One sign along time: the shortest arc between neighbouring keys under linear interpolation.
    flip = np.cumprod(np.where(np.sum(quats[:, 1:] * quats[:, :-1], axis=-1) < 0, -1.0, 1.0), axis=1)
    quats[:, 1:] *= flip[..., None]
    partners = None if partners is None else np.asarray(partners, np.int64)
    root_rest = np.array([0.0, float(np.median(motion.translations[:, :, 0, 1])), 0.0])
    for c in range(C):
        name = f"char_{c:02d}"
        first = len(nodes) + 1
        extras = {"character": c}
        if partners is not None:
            extras["partner_per_clip"] = [int(p) for p in partners[:, c]]
        nodes.append({"name": name, "children": [first], "extras": extras})
        for j in range(NUM_JOINTS):
            node = {"name": SMPL_JOINT_NAMES[j],
                    "translation": [float(v) for v in (root_rest if j == 0 else motion.rest_offsets[j])]}
            kids = [first + k for k in range(NUM_JOINTS) if SMPL_PARENTS[k] == j]
            if kids:
                node["children"] = kids
            nodes.append(node)
            target = first + j
            for path, values, kind in (("rotation", quats[c, :, j], "VEC4"),
                                       ("translation", motion.translations[c, :, j], "VEC3")):
                samplers.append({"input": times, "output": buf.add(values, kind), "interpolation": "LINEAR"})
                channels.append({"sampler": len(samplers) - 1, "target": {"node": target, "path": path}})
        # Identity inverse bind matrices: there is no mesh, the skin only declares the armature.
        skins.append({"name": name, "joints": list(range(first, first + NUM_JOINTS)), "skeleton": first})
    scene_extras = {"fps": float(fps), "frames": int(T), "characters": int(C)}
    if frames_per_clip is not None:
        scene_extras["frames_per_clip"] = int(frames_per_clip)
    if partners is not None:
        scene_extras["partners"] = partners.tolist()
    doc = {
        "asset": {"version": "2.0", "generator": "mcia"},
        "scene": 0,
        "scenes": [{"name": "scene", "nodes": [c * (NUM_JOINTS + 1) for c in range(C)], "extras": scene_extras}],
        "nodes": nodes,
        "skins": skins,
        "animations": [{"name": "scene", "channels": channels, "samplers": samplers}],
        "accessors": buf.accessors,
        "bufferViews": buf.views,
    }
    return doc, bytes(buf.data)


def pack_glb(doc: dict, binary: bytes) -> bytes:
    """A glTF document and its buffer as GLB bytes: 12-byte header, JSON chunk, BIN chunk."""
    doc = {**doc, "buffers": [{"byteLength": len(binary)}]}
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)  # the JSON chunk is padded with spaces, BIN with zeros
    binary = binary + b"\0" * (-len(binary) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return (struct.pack("<III", GLB_MAGIC, 2, total) + struct.pack("<II", len(text), CHUNK_JSON) + text
            + struct.pack("<II", len(binary), CHUNK_BIN) + binary)


def read_glb(path: str | os.PathLike) -> tuple[dict, bytes]:
    """``(JSON document, binary buffer)`` of a GLB file; a clear error when it is not one."""
    raw = Path(path).read_bytes()
    if len(raw) < 20:
        raise ValueError(f"{path}: {len(raw)} bytes, too short for a GLB file")
    magic, version, total = struct.unpack_from("<III", raw, 0)
    if magic != GLB_MAGIC or version != 2:
        raise ValueError(f"{path}: not a glTF 2.0 binary (magic {magic:#x}, version {version})")
    if total != len(raw):
        raise ValueError(f"{path}: header says {total} bytes, file has {len(raw)}")
    length, kind = struct.unpack_from("<II", raw, 12)
    if kind != CHUNK_JSON:
        raise ValueError(f"{path}: first chunk is not JSON")
    doc = json.loads(raw[20:20 + length])
    rest = 20 + length
    binary = b""
    if rest < len(raw):
        blen, bkind = struct.unpack_from("<II", raw, rest)
        if bkind != CHUNK_BIN:
            raise ValueError(f"{path}: second chunk is not BIN")
        binary = raw[rest + 8:rest + 8 + blen]
    return doc, binary


def accessor_array(doc: dict, binary: bytes, index: int) -> np.ndarray:
    """The float32 data of accessor ``index`` as ``[count, components]`` (``[count]`` for scalars)."""
    acc = doc["accessors"][index]
    view = doc["bufferViews"][acc["bufferView"]]
    width = {"SCALAR": 1, "VEC3": 3, "VEC4": 4}[acc["type"]]
    data = np.frombuffer(binary, "<f4", acc["count"] * width, view.get("byteOffset", 0) + acc.get("byteOffset", 0))
    return data if width == 1 else data.reshape(acc["count"], width)


def write_scene_glb(path: str | os.PathLike, positions: np.ndarray, joint_rotations: np.ndarray | None = None,
                    partners: np.ndarray | None = None, frames_per_clip: int | None = None,
                    fps: float = FPS) -> SceneMotion:
    """Write ``scene.glb`` for positions ``[C, T, 22, 3]`` (see the module docstring); returns the motion.

    joint_rotations ``[C, T, 21, 3, 3]`` or None; partners ``[clips, C]`` or None.
    """
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    if partners is not None:
        partners = np.asarray(partners)
        if partners.ndim != 2 or partners.shape[1] != np.shape(positions)[0]:
            raise ValueError(f"partners must be [clips, {np.shape(positions)[0]}], got {partners.shape}")
        if frames_per_clip is not None and partners.shape[0] * frames_per_clip != np.shape(positions)[1]:
            raise ValueError(f"{partners.shape[0]} clips of {frames_per_clip} frames do not make the "
                             f"{np.shape(positions)[1]} frames of positions")
    motion = scene_motion(positions, joint_rotations)
    doc, binary = scene_gltf(motion, partners, frames_per_clip, fps)
    Path(path).write_bytes(pack_glb(doc, binary))
    return motion
