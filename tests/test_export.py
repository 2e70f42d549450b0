"""SMPL BVH export: structure, rotation solvers, and write-then-read round trips on real frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mcia.data import bvh, cmu, export
from mcia.data.skeleton import NUM_JOINTS, SMPL_JOINT_NAMES, SMPL_PARENTS

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real data not found: {path}")
    return path


def read_back(path: Path) -> np.ndarray:
    """FK joint positions of an exported file, in SMPL joint order, ``[F, 22, 3]``."""
    data = bvh.read_bvh(path)
    positions, _ = bvh.forward_kinematics(data.skeleton, data.motion)
    return positions[:, [data.skeleton.index(n) for n in SMPL_JOINT_NAMES]]


@pytest.fixture(scope="module")
def daz_person() -> np.ndarray:
    positions, _, _ = cmu.load_bvh_person(need(DATA / "cmu_duets" / "60_10_scaled.bvh"))
    return positions[100:400].astype(np.float32)  # 300 real frames (10 s at 30 fps)


def test_structure(tmp_path, daz_person):
    path = tmp_path / "person.bvh"
    export.write_smpl_bvh(path, daz_person, fps=30)
    data = bvh.read_bvh(path)
    sk = data.skeleton
    assert set(sk.names) == set(SMPL_JOINT_NAMES) and sk.names[0] == "pelvis"
    for j, name in enumerate(sk.names):
        parent = SMPL_PARENTS[SMPL_JOINT_NAMES.index(name)]
        assert (sk.parents[j] < 0) if parent < 0 else sk.names[sk.parents[j]] == SMPL_JOINT_NAMES[parent]
    assert sk.channels[0] == export.ROOT_CHANNELS and all(c == export.JOINT_CHANNELS for c in sk.channels[1:])
    leaves = {sk.names[p] for p, _ in sk.end_sites}
    assert leaves == {"head", "left_foot", "right_foot", "left_wrist", "right_wrist"}
    assert data.motion.shape == (300, 6 + 3 * 21) and data.fps == pytest.approx(30.0)


def test_round_trip_constant_bones(tmp_path, daz_person):
    person = daz_person.astype(np.float64)
    bones = np.linalg.norm(person[:, 1:] - person[:, SMPL_PARENTS[1:]], axis=-1)
    assert bones.std(axis=0).max() < 2e-6  # the loader's SMPL layout has constant bone lengths
    path = tmp_path / "person.bvh"
    export.write_smpl_bvh(path, daz_person)
    np.testing.assert_allclose(read_back(path), daz_person, atol=1e-5)
    # Rotations are accepted and ignored: positions alone determine the file.
    other = tmp_path / "with_rotations.bvh"
    export.write_smpl_bvh(other, daz_person, np.broadcast_to(np.eye(3), daz_person.shape + (3,)))
    assert other.read_text() == path.read_text()


def test_round_trip_varying_bones_is_close(tmp_path):
    """CMU MB: spine1 moves against the hips (LowerBack), so the pelvis fit is approximate."""
    (_, a, _), = cmu.find_pairs(need(DATA / "cmu_interactions"))
    positions, _, _ = cmu.load_bvh_person(a)
    path = tmp_path / "mb.bvh"
    export.write_smpl_bvh(path, positions)
    error = np.linalg.norm(read_back(path) - positions, axis=-1)
    assert error.max() < 0.03 and np.median(error) < 0.01


def test_noisy_generated_like_motion(tmp_path, daz_person):
    rng = np.random.default_rng(0)
    noisy = daz_person[:50] + rng.normal(0, 0.01, daz_person[:50].shape)
    path = tmp_path / "noisy.bvh"
    export.write_smpl_bvh(path, noisy)
    back = read_back(path)
    assert np.isfinite(back).all()
    np.testing.assert_allclose(back[:, 0], noisy[:, 0], atol=1e-5)  # the root is placed exactly
    assert np.linalg.norm(back - noisy, axis=-1).max() < 0.15


def test_minimal_rotation_and_kabsch():
    rng = np.random.default_rng(1)
    u, v = rng.normal(size=(100, 3)), rng.normal(size=(100, 3))
    v[0] = -u[0]  # opposite directions
    R = export.minimal_rotation(u, v)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)
    got = np.einsum("fab,fb->fa", R, u / np.linalg.norm(u, axis=-1, keepdims=True))
    np.testing.assert_allclose(got, v / np.linalg.norm(v, axis=-1, keepdims=True), atol=1e-9)
    # Minimal: the axis is perpendicular to both directions (no twist about u).
    w = np.cross(u[1:], v[1:])
    np.testing.assert_allclose(np.einsum("fab,fb->fa", R[1:], w), w, atol=1e-9)
    np.testing.assert_allclose(export.minimal_rotation(u[:1], np.zeros((1, 3))), np.eye(3)[None])
    true = bvh.euler_to_matrix(rng.uniform(-90, 90, (10, 3)), "ZXY")
    points = rng.normal(size=(10, 4, 3))
    np.testing.assert_allclose(export.kabsch(points, np.einsum("fab,fnb->fna", true, points)), true, atol=1e-9)


def test_bad_input():
    with pytest.raises(ValueError, match=r"positions must be \[frames, 22, 3\]"):
        export.positions_to_bvh(np.zeros((5, 21, 3)))
    bad = np.zeros((5, NUM_JOINTS, 3))
    bad[2, 3, 1] = np.nan
    with pytest.raises(ValueError, match="non-finite"):
        export.positions_to_bvh(bad)


def test_partner_table(tmp_path):
    partners = np.array([[1, 0, 3, 2], [2, 3, 0, 1], [2, -1, 0, -1]])
    path = tmp_path / "partners.json"
    export.write_partners_json(path, partners, frames_per_clip=30)
    import json

    table = json.loads(path.read_text())
    assert (table["characters"], table["frames"], table["fps"]) == (4, 90, 30.0)
    assert [(c["first_frame"], c["last_frame"]) for c in table["clips"]] == [(0, 29), (30, 59), (60, 89)]
    assert table["clips"][1]["pairs"] == [[0, 2], [1, 3]] and table["clips"][1]["formed"] == [[0, 2], [1, 3]]
    assert table["clips"][2] == {"clip": 2, "first_frame": 60, "last_frame": 89, "pairs": [[0, 2]],
                                 "alone": [1, 3], "formed": []}
    with pytest.raises(ValueError, match="clip 0: character 0 names 1, who does not name it back"):
        export.partner_table(np.array([[1, 2, 1]]), 10)
    with pytest.raises(ValueError, match="index below 3"):
        export.partner_table(np.array([[3, 0, 1]]), 10)
