"""BVH reader/writer, FK and Euler angles, on synthetic files and a few real frames."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from mcia.data import bvh

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
DUET = DATA / "cmu_duets" / "60_01_scaled.bvh"
MB = DATA / "cmu_interactions" / "18_01.bvh"
ORDERS = ["XYZ", "XZY", "YXZ", "YZX", "ZXY", "ZYX"]


def real_file(path: Path) -> Path:
    if not path.is_file():
        pytest.skip(f"real data not found: {path}")
    return path


def head_text(path: Path, frames: int) -> str:
    """The file's HIERARCHY and its first ``frames`` motion rows, with a matching frame count."""
    lines = path.read_text().splitlines()
    motion = lines.index("MOTION")
    return "\n".join(lines[: motion + 1] + [f"Frames: {frames}", lines[motion + 2]] + lines[motion + 3 : motion + 3 + frames]) + "\n"


TINY = """HIERARCHY
ROOT root
{
\tOFFSET 0 0 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT child
\t{
\t\tOFFSET 0 1 0
\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0 0 2
\t\t}
\t}
}
MOTION
Frames: 2
Frame Time: 0.5
1 2 3 90 0 0 0 0 0
0 0 0 90 90 0 0 0 0
"""


def test_tiny_fk_follows_channel_order():
    data = bvh.parse_bvh(TINY, "tiny.bvh")
    sk = data.skeleton
    assert sk.names == ("root", "child") and list(sk.parents) == [-1, 0]
    assert sk.channels[1] == ("Zrotation", "Xrotation", "Yrotation")
    assert data.frame_time == 0.5 and data.motion.shape == (2, 9)
    positions, rotations = bvh.forward_kinematics(sk, data.motion)
    sites = bvh.end_site_positions(sk, positions, rotations)
    # Frame 0: Rz(90) maps +y to -x; root at (1, 2, 3); the End Site z offset is unchanged.
    np.testing.assert_allclose(positions[0, 1], [0, 2, 3], atol=1e-12)
    np.testing.assert_allclose(sites[0, 0], [0, 2, 5], atol=1e-12)
    # Frame 1: R = Rz(90) @ Rx(90): +y -> (Rx) +z -> (Rz) +z; +z -> (Rx) -y -> (Rz) +x.
    np.testing.assert_allclose(positions[1, 1], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(sites[1, 0], [2, 0, 1], atol=1e-12)


@pytest.mark.parametrize("order", ORDERS)
def test_euler_round_trip(order):
    rng = np.random.default_rng(0)
    angles = rng.uniform(-180, 180, (500, 3))
    angles[:, 1] = rng.uniform(-89, 89, 500)
    back = bvh.matrix_to_euler(bvh.euler_to_matrix(angles, order), order)
    np.testing.assert_allclose(back, angles, atol=1e-6)
    # At gimbal lock the angles are not unique, but the matrix must be reproduced.
    angles[:20, 1] = 90.0
    angles[20:40, 1] = -90.0
    matrices = bvh.euler_to_matrix(angles, order)
    again = bvh.euler_to_matrix(bvh.matrix_to_euler(matrices, order), order)
    np.testing.assert_allclose(again, matrices, atol=1e-9)


def test_euler_order_is_product_in_written_order():
    a = np.array([30.0, -20.0, 75.0])
    expected = (
        bvh.euler_to_matrix(a[:1], "Y") @ bvh.euler_to_matrix(a[1:2], "Z") @ bvh.euler_to_matrix(a[2:], "X")
    )
    np.testing.assert_allclose(bvh.euler_to_matrix(a, "YZX"), expected, atol=1e-12)
    rz = bvh.euler_to_matrix(np.array([90.0]), "Z")
    np.testing.assert_allclose(rz @ [1.0, 0, 0], [0, 1, 0], atol=1e-12)


def test_real_daz_frames():
    data = bvh.parse_bvh(head_text(real_file(DUET), 30), "60_01_scaled.bvh")
    sk = data.skeleton
    assert sk.num_joints == 43 and sk.num_channels == 132 and len(sk.end_sites) == 14
    assert sk.names[0] == "hip" and sk.channels[0][:3] == bvh.POSITION_CHANNELS
    assert all(c == ("Zrotation", "Xrotation", "Yrotation") for c in sk.channels[1:])
    positions, rotations = bvh.forward_kinematics(sk, data.motion)
    # Known first row: hip at (-0.537652, 0.658012, -0.017330) units.
    np.testing.assert_allclose(positions[0, 0], [-0.537652, 0.658012, -0.017330])
    head, lfoot = sk.index("head"), sk.index("lFoot")
    assert np.all(positions[:, head, 1] > 1.0) and np.all(positions[:, head, 1] < 1.2)
    toes = bvh.end_site_positions(sk, positions, rotations)[:, [e for e, (p, _) in enumerate(sk.end_sites) if p == lfoot]]
    assert np.all(np.abs(toes[..., 1]) < 0.15)  # toes near the floor (units)
    np.testing.assert_allclose(rotations @ np.swapaxes(rotations, -1, -2), np.broadcast_to(np.eye(3), rotations.shape), atol=1e-12)


def test_real_mb_frames():
    data = bvh.parse_bvh(head_text(real_file(MB), 10), "18_01.bvh")
    sk = data.skeleton
    assert sk.num_joints == 31 and sk.num_channels == 96 and len(sk.end_sites) == 7
    assert sk.names[0] == "Hips" and sk.channels[1] == ("Zrotation", "Yrotation", "Xrotation")
    positions, _ = bvh.forward_kinematics(sk, data.motion)
    assert 0.95 < positions[1, 0, 1] * 0.056444 < 1.1  # hip height in metres


def test_write_read_round_trip(tmp_path):
    original = bvh.parse_bvh(head_text(real_file(DUET), 60), "60_01_scaled.bvh")
    out = tmp_path / "copy.bvh"
    bvh.write_bvh(out, original.skeleton, original.motion, original.frame_time)
    again = bvh.read_bvh(out)
    assert again.skeleton.names == original.skeleton.names
    assert again.skeleton.channels == original.skeleton.channels
    np.testing.assert_array_equal(again.skeleton.parents, original.skeleton.parents)
    assert len(again.skeleton.end_sites) == len(original.skeleton.end_sites)
    assert again.frame_time == pytest.approx(original.frame_time)
    np.testing.assert_allclose(again.motion, original.motion, atol=1e-6)
    p0, r0 = bvh.forward_kinematics(original.skeleton, original.motion)
    p1, r1 = bvh.forward_kinematics(again.skeleton, again.motion)
    np.testing.assert_allclose(p1, p0, atol=1e-5)
    np.testing.assert_allclose(
        bvh.end_site_positions(again.skeleton, p1, r1), bvh.end_site_positions(original.skeleton, p0, r0), atol=1e-5
    )


def test_full_file_parses_fast():
    start = time.perf_counter()
    data = bvh.read_bvh(real_file(DUET))
    elapsed = time.perf_counter() - start
    assert data.motion.shape == (2242, 132)
    assert elapsed < 2.0, f"parsing took {elapsed:.2f} s"


def _edit(text: str, line: int, new: str | None) -> str:
    """Replace (or delete, new=None) 1-based ``line``."""
    lines = text.splitlines()
    if new is None:
        del lines[line - 1]
    else:
        lines[line - 1] = new
    return "\n".join(lines) + "\n"


TINY_ROWS = 19  # 1-based line of the first motion row of TINY


@pytest.mark.parametrize(
    "name, make, line, words",
    [
        ("short_row", lambda t: _edit(t, TINY_ROWS + 1, "0 0 0 90 90 0 0 0"), TINY_ROWS + 1, "expected 9 values, got 8"),
        ("long_row", lambda t: _edit(t, TINY_ROWS, "1 2 3 90 0 0 0 0 0 7"), TINY_ROWS, "expected 9 values, got 10"),
        ("non_numeric", lambda t: _edit(t, TINY_ROWS + 1, "0 0 0 90 abc 0 0 0 0"), TINY_ROWS + 1, "'abc' is not a number"),
        ("nan", lambda t: _edit(t, TINY_ROWS + 1, "0 0 0 90 nan 0 0 0 0"), TINY_ROWS + 1, "non-finite"),
        ("inf", lambda t: _edit(t, TINY_ROWS, "1 2 inf 90 0 0 0 0 0"), TINY_ROWS, "non-finite"),
        ("missing_frame", lambda t: _edit(t, TINY_ROWS + 1, None), TINY_ROWS, "1 of 2 frames"),
        ("extra_frame", lambda t: t + "0 0 0 0 0 0 0 0 0\n", TINY_ROWS + 2, "more motion rows"),
        ("unknown_keyword", lambda t: _edit(t, 8, "\t\tOFFSET 0 1 0\n\t\tSCALE 2"), 9, "unknown keyword 'SCALE'"),
        ("bad_channel", lambda t: _edit(t, 9, "\t\tCHANNELS 3 Zrotation Xrotation Wrotation"), 9, "unknown channel"),
        ("offset_nan", lambda t: _edit(t, 8, "\t\tOFFSET 0 nan 0"), 8, "non-finite"),
        ("missing_brace", lambda t: t.replace("}\nMOTION", "MOTION"), 14, "unexpected end of HIERARCHY"),
        ("truncated_hierarchy", lambda t: "\n".join(t.splitlines()[:10]) + "\n", 10, "unexpected end"),
        ("bad_frame_count", lambda t: t.replace("Frames: 2", "Frames: two"), 17, "frame count"),
        ("bad_frame_time", lambda t: t.replace("Frame Time: 0.5", "Frame Time: -1"), 18, "frame time"),
    ],
)
def test_malformed_files_name_file_and_line(tmp_path, name, make, line, words):
    path = tmp_path / f"{name}.bvh"
    path.write_text(make(TINY))
    with pytest.raises(ValueError) as info:
        bvh.read_bvh(path)
    message = str(info.value)
    assert message.startswith(f"{name}.bvh:{line}: "), message
    assert words in message, message


def test_real_row_error_message(tmp_path):
    text = head_text(real_file(DUET), 3)
    lines = text.splitlines()
    lines[275] = " ".join(lines[275].split()[:-1])  # line 276: the first motion row
    path = tmp_path / "60_01_scaled.bvh"
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError, match=r"^60_01_scaled\.bvh:276: expected 132 values, got 131$"):
        bvh.read_bvh(path)
