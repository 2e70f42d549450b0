"""Real two-person loaders: CMU salsa (DAZ figure), CMU 18/19 (MotionBuilder skeleton), errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mcia.data import bvh, cmu, interhuman
from mcia.data.skeleton import FPS, SMPL_PARENTS

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
DUETS = DATA / "cmu_duets"
INTERACTIONS = DATA / "cmu_interactions"


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"real data not found: {path}")
    return path


def head_text(path: Path, frames: int, frame_time: str | None = None) -> str:
    lines = path.read_text().splitlines()
    motion = lines.index("MOTION")
    time_line = lines[motion + 2] if frame_time is None else f"Frame Time: {frame_time}"
    return "\n".join(lines[: motion + 1] + [f"Frames: {frames}", time_line] + lines[motion + 3 : motion + 3 + frames]) + "\n"


def horizontal_hip_distance(m: cmu.TwoPersonMotion) -> np.ndarray:
    d = m.positions[0, :, 0] - m.positions[1, :, 0]
    return np.hypot(d[:, 0], d[:, 2])


def world_rotations(local: np.ndarray) -> np.ndarray:
    """Compose SMPL-tree local rotations back to world ones, ``[F, 22, 3, 3]``."""
    world = np.empty_like(local, dtype=np.float64)
    for j, p in enumerate(SMPL_PARENTS):
        world[:, j] = local[:, j] if p < 0 else world[:, p] @ local[:, j]
    return world


@pytest.fixture(scope="module")
def duet10() -> cmu.TwoPersonMotion:
    (pair,) = cmu.load_duets(need(DUETS), trials=["10"])
    return pair


@pytest.fixture(scope="module")
def handshake() -> cmu.TwoPersonMotion:
    (trial, a, b), = cmu.find_pairs(need(INTERACTIONS))
    return cmu.load_pair(a, b)


def test_duet_shapes_rate_and_distance(duet10):
    frames = 1197 // 2 + 1  # 60 -> 30 fps keeps every other frame, from frame 0
    assert duet10.positions.shape == (2, frames, 22, 3) and duet10.positions.dtype == np.float32
    assert duet10.rotations.shape == (2, frames, 22, 3, 3) and duet10.rotations.dtype == np.float32
    assert duet10.fps == FPS == 30
    assert duet10.name == "60_10+61_10"
    assert Path(duet10.files[0]).name == "60_10_scaled.bvh"
    median = float(np.median(horizontal_hip_distance(duet10)))
    assert 0.70 < median < 0.76  # SOURCE.md: 0.73 m for pair 10
    hips = np.median(duet10.positions[:, :, 0, 1], axis=1)
    assert np.all((hips > 0.7) & (hips < 0.9)), hips
    head = np.median(duet10.positions[:, :, 15, 1], axis=1)
    assert np.all((head > 1.25) & (head < 1.55)), head
    # Grounded: the lowest foot joint is at the floor, rarely below it.
    lowest = duet10.positions[:, :, [7, 8, 10, 11], 1].min(-1)
    assert abs(np.percentile(lowest, 1)) < 1e-6 and np.percentile(lowest, 50) < 0.06


def test_duet_positions_are_exact_fk(duet10):
    """Returned joints are the scaled FK positions of the source joints at every other frame."""
    data = bvh.read_bvh(Path(duet10.files[0]))
    frames = np.array([0, 2, 100, 1196])
    positions, rotations = bvh.forward_kinematics(data.skeleton, data.motion[frames])
    sk = data.skeleton
    scale = cmu.DAZ_SUBJECT_SCALES[60]
    floor = positions[0, 0, 1] * scale - duet10.positions[0, 0, 0, 1]  # the pair's floor offset
    got = duet10.positions[0, frames // 2].astype(np.float64)
    got[..., 1] += floor
    for smpl, name in [(0, "hip"), (4, "lShin"), (8, "rFoot"), (15, "head"), (21, "rHand")]:
        np.testing.assert_allclose(got[:, smpl], positions[:, sk.index(name)] * scale, atol=2e-6)
    np.testing.assert_allclose(
        got[:, 9], 0.5 * scale * (positions[:, sk.index("chest")] + positions[:, sk.index("neck")]), atol=2e-6
    )
    toe = [e for e, (p, _) in enumerate(sk.end_sites) if p == sk.index("lFoot")][0]
    np.testing.assert_allclose(got[:, 10], bvh.end_site_positions(sk, positions, rotations)[:, toe] * scale, atol=2e-6)
    # Pelvis rotation is the hip's world rotation.
    np.testing.assert_allclose(duet10.rotations[0, frames // 2, 0], rotations[:, 0], atol=1e-6)


def test_rotations_compose_to_the_bones(duet10, handshake):
    """World rotations composed from the local ones carry each source bone onto the positions."""
    for m, path, child, parent, source in [
        (duet10, duet10.files[0], 7, 4, "lFoot"),  # knee rotation moves the lFoot offset
        (handshake, handshake.files[1], 18, 16, "LeftForeArm"),
    ]:
        data = bvh.read_bvh(Path(path))
        scale = cmu.DAZ_SUBJECT_SCALES[60] if m is duet10 else cmu.CMU_ASF_UNIT_METRES
        offset = data.skeleton.offsets[data.skeleton.index(source)] * scale
        person = 0 if m is duet10 else 1
        world = world_rotations(m.rotations[person].astype(np.float64))
        bone = m.positions[person, :, child] - m.positions[person, :, parent]
        np.testing.assert_allclose(np.einsum("fab,b->fa", world[:, parent], offset), bone, atol=1e-5)
        eye = np.broadcast_to(np.eye(3), m.rotations.shape)
        np.testing.assert_allclose(m.rotations @ np.swapaxes(m.rotations, -1, -2), eye, atol=1e-5)


def test_handshake_pair_cmu_mb(handshake):
    assert handshake.name == "18_01+19_01"
    assert handshake.positions.shape == (2, 76, 22, 3)  # 303 motion frames, 120 -> 30 fps
    hips = np.median(handshake.positions[:, :, 0, 1], axis=1)
    assert np.all((hips > 0.95) & (hips < 1.06)), hips
    distance = horizontal_hip_distance(handshake)
    assert abs(distance[0] - 1.98) < 0.02
    assert abs(distance.min() - 0.737) < 0.01
    # Derived joints follow the documented rule.
    p = handshake.positions[0]
    np.testing.assert_allclose(p[:, 13], p[:, 9] + (p[:, 16] - p[:, 9]) / 3, atol=1e-6)


def test_find_pairs_real():
    pairs = cmu.find_pairs(need(DUETS))
    assert [t for t, _, _ in pairs] == ["01", "02", "03", "04", "05", "06", "07", "09", "10", "11", "12", "13", "14"]
    assert all(a.name.startswith("60_") and b.name.startswith("61_") for _, a, b in pairs)


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def test_frame_count_mismatch(tmp_path):
    src = need(DUETS / "60_10_scaled.bvh")
    a = _write(tmp_path / "60_01.bvh", head_text(src, 8))
    b = _write(tmp_path / "61_01.bvh", head_text(src, 10))
    with pytest.raises(ValueError, match=r"60_01\.bvh and 61_01\.bvh: frame counts differ"):
        cmu.load_pair(a, b)
    # find_pairs accepts the plain 60_NN.bvh naming.
    assert [(t, x.name, y.name) for t, x, y in cmu.find_pairs(tmp_path)] == [("01", "60_01.bvh", "61_01.bvh")]


def test_missing_partner(tmp_path):
    src = need(DUETS / "60_10_scaled.bvh")
    _write(tmp_path / "60_01_scaled.bvh", head_text(src, 4))
    _write(tmp_path / "61_01_scaled.bvh", head_text(src, 4))
    _write(tmp_path / "60_02_scaled.bvh", head_text(src, 4))
    with pytest.raises(ValueError, match=r"60_02_scaled\.bvh: missing partner file for trial 02"):
        cmu.find_pairs(tmp_path)
    with pytest.raises(ValueError, match="partner file not found"):
        cmu.load_pair(tmp_path / "60_02_scaled.bvh", tmp_path / "61_02_scaled.bvh")


def test_unknown_skeleton_and_subject(tmp_path):
    text = head_text(need(DUETS / "60_10_scaled.bvh"), 4)
    odd = _write(tmp_path / "x.bvh", text.replace("ROOT hip", "ROOT pelvis_root"))
    with pytest.raises(ValueError, match=r"x\.bvh: unknown skeleton .*daz .*cmu_mb"):
        cmu.load_bvh_person(odd)
    stranger = _write(tmp_path / "62_01.bvh", text)
    with pytest.raises(ValueError, match=r"62_01\.bvh: no metres-per-unit scale known for subject 62"):
        cmu.load_bvh_person(stranger)
    positions, _, _ = cmu.load_bvh_person(stranger, scale=1.0)
    reference, _, _ = cmu.load_bvh_person(_write(tmp_path / "60_01.bvh", text))
    np.testing.assert_allclose(positions * 1.30, reference, atol=1e-9)  # scale applies to everything


def test_nan_in_file(tmp_path):
    lines = head_text(need(DUETS / "60_10_scaled.bvh"), 4).splitlines()
    row = lines[277].split()
    row[5] = "nan"
    lines[277] = " ".join(row)
    bad = _write(tmp_path / "60_01.bvh", "\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"60_01\.bvh:278: non-finite"):
        cmu.load_bvh_person(bad)


def test_resample_interpolates_positions_and_rotations():
    source_fps, frames = 50.0, 26  # 0.5 s: not an integer multiple of 30 fps
    t = np.arange(frames) / source_fps
    angle = np.deg2rad(120.0) * t  # constant angular velocity about y
    translations = np.stack([t, 2 * t, -t], -1)[:, None]  # [F, 1, 3], linear in time
    rotations = bvh.euler_to_matrix(np.rad2deg(angle)[:, None, None], "Y")  # [F, 1, 3, 3]
    trans, rots = cmu.resample_local(translations, rotations, source_fps, 30.0)
    out_t = np.arange(16) / 30.0
    assert trans.shape == (16, 1, 3) and rots.shape == (16, 1, 3, 3)
    np.testing.assert_allclose(trans[:, 0], np.stack([out_t, 2 * out_t, -out_t], -1), atol=1e-12)
    expected = bvh.euler_to_matrix(np.rad2deg(np.deg2rad(120.0) * out_t)[:, None, None], "Y")
    np.testing.assert_allclose(rots, expected, atol=1e-9)
    # Integer ratio decimates.
    trans, rots = cmu.resample_local(translations, rotations, 60.0, 30.0)
    np.testing.assert_array_equal(trans, translations[::2])


def test_load_person_interpolates_non_integer_rate(tmp_path):
    src = need(INTERACTIONS / "18_01.bvh")
    path = _write(tmp_path / "18_01.bvh", head_text(src, 41, frame_time=f"{1 / 45:.10f}"))
    positions, rotations, fps = cmu.load_bvh_person(path)
    assert fps == 30.0 and positions.shape == (27, 22, 3)  # 40 motion frames at 45 fps -> 27 at 30
    # Output frame 2 (t = 1/15 s) is source frame 3 at 45 fps exactly; frame 1 lies between 1 and 2.
    data = bvh.read_bvh(path)
    world, _ = bvh.forward_kinematics(data.skeleton, data.motion[1:])
    hips = world[:, 0] * cmu.CMU_ASF_UNIT_METRES
    np.testing.assert_allclose(positions[2, 0], hips[3], atol=1e-6)
    assert np.all(np.minimum(hips[1], hips[2]) - 1e-9 <= positions[1, 0]) and np.all(positions[1, 0] <= np.maximum(hips[1], hips[2]) + 1e-9)
    np.testing.assert_allclose(positions[1, 0], hips[1] + 0.5 * (hips[2] - hips[1]), atol=1e-6)


# ----------------------------------------------------------------------------------------------
# InterHuman format, on tiny files written here


def _random_rotations(rng, shape) -> np.ndarray:
    return bvh.euler_to_matrix(rng.uniform(-80, 80, shape + (3,)), "ZXY")


def _interhuman_file(rng, frames: int, y_up: np.ndarray, local: np.ndarray, columns: int = 492) -> np.ndarray:
    """A person file from y-up positions ``[F, 22, 3]`` and local rotations ``[F, 21, 3, 3]``."""
    data = rng.normal(size=(frames, columns))  # unused joints and hand rotations: noise
    z_up = y_up @ interhuman.Z_UP_TO_Y_UP  # inverse of the loader's (x, y, z) -> (x, z, -y)
    data[:, :66] = z_up.reshape(frames, 66)
    six = interhuman.matrix_to_rotation_6d(local)
    six[..., 3:] = 2.0 * six[..., 3:] + 0.3 * six[..., :3]  # not orthonormal: Gram-Schmidt fixes it
    data[:, 186:312] = six.reshape(frames, 126)
    return data.astype(np.float32)


@pytest.fixture()
def interhuman_root(tmp_path):
    rng = np.random.default_rng(0)
    truth = {}
    for name, frames in [("1", 7), ("2", 5)]:
        for person in ("person1", "person2"):
            y_up = rng.normal(size=(frames, 22, 3)) + [0.0, 1.0, 0.0]
            local = _random_rotations(rng, (frames, 21))
            folder = tmp_path / "motions_processed" / person
            folder.mkdir(parents=True, exist_ok=True)
            np.save(folder / f"{name}.npy", _interhuman_file(rng, frames, y_up, local))
            truth[name, person] = (y_up, local)
    return tmp_path, truth


def test_interhuman_tiny_files(interhuman_root):
    root, truth = interhuman_root
    pairs = interhuman.load_interhuman(root, ground=False)
    assert [p.name for p in pairs] == ["1", "2"]
    first = pairs[0]
    assert first.positions.shape == (2, 7, 22, 3) and first.rotations.shape == (2, 7, 22, 3, 3)
    assert first.fps == 30.0 and first.positions.dtype == np.float32
    for k, person in enumerate(("person1", "person2")):
        y_up, local = truth["1", person]
        np.testing.assert_allclose(first.positions[k], y_up, atol=1e-5)
        np.testing.assert_allclose(first.rotations[k, :, 1:], local, atol=1e-5)
        np.testing.assert_array_equal(first.rotations[k, :, 0], np.broadcast_to(np.eye(3), (7, 3, 3)))
    # Axis map: InterHuman's z (up) becomes y; y becomes -z.
    raw = np.load(root / "motions_processed" / "person1" / "1.npy")
    np.testing.assert_allclose(first.positions[0, :, 3, 1], raw[:, 9 + 2], atol=1e-6)
    np.testing.assert_allclose(first.positions[0, :, 3, 2], -raw[:, 9 + 1], atol=1e-6)
    grounded = interhuman.load_interhuman(root, names=["1"])[0]
    shift = first.positions[..., 1] - grounded.positions[..., 1]
    np.testing.assert_allclose(shift, cmu.floor_height(first.positions), atol=1e-5)


def test_interhuman_errors(interhuman_root):
    root, _ = interhuman_root
    folder = root / "motions_processed"
    np.save(folder / "person1" / "3.npy", np.zeros((4, 262), np.float32))
    np.save(folder / "person2" / "3.npy", np.zeros((4, 262), np.float32))
    with pytest.raises(ValueError, match=r"3\.npy: expected \[frames, 186 \+ 6k\].*got shape \(4, 262\)"):
        interhuman.load_interhuman(root, names=["3"])
    rng = np.random.default_rng(3)
    np.save(folder / "person1" / "4.npy", rng.normal(size=(4, 492)).astype(np.float32))
    with pytest.raises(ValueError, match=r"person2/4\.npy: missing partner file"):
        interhuman.load_interhuman(root, names=["4"])
    np.save(folder / "person2" / "4.npy", rng.normal(size=(5, 492)).astype(np.float32))
    with pytest.raises(ValueError, match="frame counts differ"):
        interhuman.load_interhuman(root, names=["4"])
    np.save(folder / "person2" / "4.npy", np.zeros((4, 492), np.float32))
    with pytest.raises(ValueError, match=r"4\.npy: degenerate 6D rotation of joint 1 in frame 0"):
        interhuman.load_interhuman(root, names=["4"])
    bad = np.load(folder / "person1" / "1.npy")
    bad[2, 10] = np.inf
    np.save(folder / "person1" / "1.npy", bad)
    with pytest.raises(ValueError, match=r"1\.npy: non-finite value in frame 2"):
        interhuman.load_interhuman(root, names=["1"])
