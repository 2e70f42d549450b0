"""scene.glb: rotations from the model, exact joint positions, the file layout, and a real Blender import."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from mcia.data import blender_import, cmu, export, gltf
from mcia.data.skeleton import NUM_JOINTS, SMPL_JOINT_NAMES, SMPL_PARENTS

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
DUETS = DATA / "cmu_duets"


def axis_angle(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations ``[..., 3, 3]`` about unit ``axis [..., 3]`` by ``angle [...]`` (Rodrigues)."""
    K = np.zeros(axis.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -axis[..., 2], axis[..., 1], -axis[..., 0]
    K = K - np.swapaxes(K, -1, -2)
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * K + (1 - c) * K @ K


def synthetic_scene(characters: int = 3, frames: int = 40, seed: int = 0):
    """Consistent motion: smooth random local rotations over T-pose bones, FK positions.

    -> positions ``[C, T, 22, 3]``, local rotations ``[C, T, 22, 3, 3]`` (joint 0 world).
    """
    rng = np.random.default_rng(seed)
    offsets = export.REST_DIRECTIONS * rng.uniform(0.08, 0.4, (NUM_JOINTS, 1))
    axis = rng.normal(size=(characters, 1, NUM_JOINTS, 3))
    axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
    t = np.arange(frames)[None, :, None] / 30.0
    angle = 0.6 * np.sin(2 * np.pi * rng.uniform(0.3, 1.0, (characters, 1, NUM_JOINTS)) * t + rng.uniform(0, 6, (characters, 1, NUM_JOINTS)))
    local = axis_angle(np.broadcast_to(axis, (characters, frames, NUM_JOINTS, 3)), angle)
    world = gltf.world_rotations(local)
    positions = np.zeros((characters, frames, NUM_JOINTS, 3))
    positions[:, :, 0] = np.array([0.0, 0.95, 0.0]) + np.arange(characters)[:, None, None] * np.array([1.5, 0, 0]) \
        + 0.3 * np.sin(t) * np.array([1.0, 0.0, 0.5])
    for j in range(1, NUM_JOINTS):
        p = SMPL_PARENTS[j]
        positions[:, :, j] = positions[:, :, p] + np.einsum("ctab,b->cta", world[:, :, p], offsets[j])
    return positions, local


def forward(motion: gltf.SceneMotion) -> np.ndarray:
    """World joint positions ``[C, T, 22, 3]`` of the file's animation (glTF's node transforms)."""
    world = gltf.world_rotations(motion.rotations)
    out = np.zeros(motion.translations.shape)
    out[..., 0, :] = motion.translations[..., 0, :]
    for j in range(1, NUM_JOINTS):
        p = SMPL_PARENTS[j]
        out[..., j, :] = out[..., p, :] + np.einsum("...ab,...b->...a", world[..., p, :, :], motion.translations[..., j, :])
    return out


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    rel = np.swapaxes(a, -1, -2) @ b
    return np.degrees(np.arccos(np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1, 1)))


def test_rotations_from_6d_match_columns():
    positions, local = synthetic_scene(1, 5)
    d6 = np.concatenate([local[..., :, 0], local[..., :, 1]], axis=-1)
    np.testing.assert_allclose(gltf.rotations_from_6d(d6), local, atol=1e-9)


@pytest.mark.parametrize("with_rotations", [True, False])
def test_motion_reproduces_positions(with_rotations):
    positions, local = synthetic_scene()
    motion = gltf.scene_motion(positions, local[:, :, 1:] if with_rotations else None)
    assert motion.rest_offsets.shape == (NUM_JOINTS, 3) and motion.rotations.shape == local.shape
    np.testing.assert_allclose(forward(motion), positions, atol=1e-9)
    np.testing.assert_allclose(gltf.world_rotations(motion.rotations) @ np.swapaxes(gltf.world_rotations(motion.rotations), -1, -2),
                               np.broadcast_to(np.eye(3), local.shape), atol=1e-9)


def test_predicted_twist_survives_and_solved_loses_it():
    """A joint's rotation since frame 0 (independent of the rest pose) follows the predicted one."""
    positions, local = synthetic_scene(characters=2, frames=60)

    def change(w):
        return w @ np.swapaxes(w[:, :1], -1, -2)

    truth = change(gltf.world_rotations(local))
    predicted = angle_deg(truth, change(gltf.world_rotations(gltf.scene_motion(positions, local[:, :, 1:]).rotations)))
    solved = angle_deg(truth, change(gltf.world_rotations(gltf.scene_motion(positions).rotations)))
    leaves = [15, 20, 21, 10, 11]  # the solver copies the parent's rotation here
    assert np.percentile(predicted, 95) < 6.0, np.percentile(predicted, 95)
    assert np.percentile(solved[..., leaves], 95) > 20.0  # the check can tell them apart


def test_aim_keeps_twist_about_the_bone():
    """With positions that disagree with the rotations, the bone still points at its child and
    the turn applied to the prediction is a pure swing (no turn about the bone)."""
    positions, local = synthetic_scene(1, 10, seed=3)
    noisy = positions + np.random.default_rng(1).normal(0, 0.01, positions.shape)
    _, offsets = gltf.fit_root_rotations(noisy, local[:, :, 1:])
    aimed = gltf.aim_rotations(noisy, local[:, :, 1:], offsets)
    world = gltf.world_rotations(aimed)
    knee, ankle = 4, 7
    bone = noisy[..., ankle, :] - noisy[..., knee, :]
    aimed_bone = np.einsum("...ab,b->...a", world[..., knee, :, :], offsets[ankle])
    cos = np.sum(bone * aimed_bone, -1) / np.linalg.norm(bone, axis=-1) / np.linalg.norm(aimed_bone, axis=-1)
    assert cos.min() > 1 - 1e-9


@pytest.mark.skipif(not DUETS.is_dir(), reason="../shared/data/cmu_duets not present")
def test_real_pair_rotations_follow_the_data():
    m = cmu.load_pair(DUETS / "60_05_scaled.bvh", DUETS / "61_05_scaled.bvh")
    positions, rotations = m.positions[:, :90].astype(np.float64), m.rotations[:, :90].astype(np.float64)
    motion = gltf.scene_motion(positions, rotations[:, :, 1:])
    np.testing.assert_allclose(forward(motion), positions, atol=1e-6)
    change = lambda w: w @ np.swapaxes(w[:, :1], -1, -2)  # noqa: E731
    err = angle_deg(change(gltf.world_rotations(rotations)), change(gltf.world_rotations(motion.rotations)))
    solved = angle_deg(change(gltf.world_rotations(rotations)),
                       change(gltf.world_rotations(gltf.scene_motion(positions).rotations)))
    head = 15
    assert np.percentile(err, 95) < 10.0 and err[..., head].max() < 5.0
    assert np.percentile(solved[..., head], 95) > 20.0  # the solved head copies the neck's rotation


def test_bad_input_is_named():
    positions, local = synthetic_scene(2, 6)
    with pytest.raises(ValueError, match="positions must be"):
        gltf.scene_motion(positions[..., :2])
    with pytest.raises(ValueError, match="joint_rotations must be"):
        gltf.scene_motion(positions, local)
    with pytest.raises(ValueError, match="clips of 4 frames"):
        gltf.write_scene_glb("unused.glb", positions, partners=np.array([[1, 0]]), frames_per_clip=4)
    with pytest.raises(ValueError, match="not a glTF"):
        gltf.read_glb(__file__)


def test_glb_layout(tmp_path):
    positions, local = synthetic_scene(3, 20)
    partners = np.array([[1, 0, -1], [2, -1, 0]])
    path = tmp_path / "scene.glb"
    gltf.write_scene_glb(path, positions, local[:, :, 1:], partners=partners, frames_per_clip=10, fps=30)
    doc, binary = gltf.read_glb(path)
    assert doc["asset"]["version"] == "2.0"
    roots = [doc["nodes"][i] for i in doc["scenes"][0]["nodes"]]
    assert [n["name"] for n in roots] == ["char_00", "char_01", "char_02"]
    assert [s["name"] for s in doc["skins"]] == ["char_00", "char_01", "char_02"]
    assert [doc["nodes"][j]["name"] for j in doc["skins"][1]["joints"]] == list(SMPL_JOINT_NAMES)
    assert roots[2]["extras"]["partner_per_clip"] == [-1, 0]
    assert doc["scenes"][0]["extras"] == {"fps": 30.0, "frames": 20, "characters": 3, "frames_per_clip": 10,
                                          "partners": partners.tolist()}
    anim = doc["animations"][0]
    assert len(anim["channels"]) == 3 * NUM_JOINTS * 2
    times = gltf.accessor_array(doc, binary, anim["samplers"][0]["input"])
    np.testing.assert_allclose(times, np.arange(20) / 30, atol=1e-6)
    # Left wrist of character 1: its translation channel equals the bone in the parent's frame.
    wrist = doc["skins"][1]["joints"][20]
    ch = [c for c in anim["channels"] if c["target"] == {"node": wrist, "path": "translation"}][0]
    values = gltf.accessor_array(doc, binary, anim["samplers"][ch["sampler"]]["output"])
    motion = gltf.scene_motion(positions, local[:, :, 1:])
    np.testing.assert_allclose(values, motion.translations[1, :, 20], atol=1e-6)


BLENDER_PROBE = r"""
import json, sys
import bpy
args = sys.argv[sys.argv.index("--") + 1:]
sys.path.insert(0, args[0])
import blender_import
bpy.ops.wm.read_factory_settings(use_empty=True)
blender_import.import_scene(args[1])
scene = bpy.context.scene
arms = sorted((o for o in scene.objects if o.type == "ARMATURE"), key=lambda o: o.name)
out = {"armatures": [o.name for o in arms], "fps": scene.render.fps / scene.render.fps_base,
       "frame_start": scene.frame_start, "frame_end": scene.frame_end,
       "action_range": [list(o.animation_data.action.frame_range) for o in arms],
       "partner_per_clip": [list(o["partner_per_clip"]) for o in arms],
       "markers": sorted([m.frame, m.name] for m in scene.timeline_markers), "heads": {}}
for f in json.loads(args[3]):
    scene.frame_set(f)
    out["heads"][str(f)] = [{b.name: list(o.matrix_world @ b.head) for b in o.pose.bones} for o in arms]
json.dump(out, open(args[2], "w"))
"""


def blender_read(glb: Path, frames: list[int], tmp_path: Path) -> dict:
    """Import ``glb`` in headless Blender (mcia.data.blender_import) and read back its armatures,
    rate, frame range, markers and every joint's world position at ``frames``."""
    probe = tmp_path / "probe.py"
    probe.write_text(BLENDER_PROBE)
    result = tmp_path / "result.json"
    proc = subprocess.run(["blender", "-b", "--factory-startup", "--python-exit-code", "1", "--python", str(probe),
                           "--", str(Path(blender_import.__file__).parent), str(glb), str(result), json.dumps(frames)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and result.is_file(), proc.stdout[-2000:] + proc.stderr[-2000:]
    return json.loads(result.read_text())


@pytest.mark.skipif(shutil.which("blender") is None, reason="blender not installed (CI installs it)")
def test_blender_imports_the_scene(tmp_path):
    """Headless Blender: armature count, frame range, fps, markers and joint world positions to 1 cm."""
    positions, local = synthetic_scene(3, 45)
    partners = np.array([[1, 0, -1], [2, -1, 0], [-1, 2, 1]])
    glb = tmp_path / "scene.glb"
    gltf.write_scene_glb(glb, positions, local[:, :, 1:], partners=partners, frames_per_clip=15, fps=30)
    frames = [0, 22, 44]
    out = blender_read(glb, frames, tmp_path)
    assert out["armatures"] == ["char_00", "char_01", "char_02"]
    assert out["fps"] == pytest.approx(30.0)
    assert (out["frame_start"], out["frame_end"]) == (0, 44)
    assert all(r == [0.0, 44.0] for r in out["action_range"])
    assert out["partner_per_clip"][2] == [-1, 0, 1]
    assert out["markers"] == [[0, "clip 0: 0+1 2"], [15, "clip 1: 0+2 1"], [30, "clip 2: 1+2 0"]]
    for f in frames:
        for c in range(3):
            heads = out["heads"][str(f)][c]
            got = np.array([heads[name] for name in SMPL_JOINT_NAMES])
            got = np.stack([got[:, 0], got[:, 2], -got[:, 1]], axis=-1)  # Blender z-up -> glTF y-up
            np.testing.assert_allclose(got, positions[c, f], atol=0.01)
