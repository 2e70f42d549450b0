"""experiments.generate's scene files: scene.glb (and Blender reading it back against scene.npz),
scene.html, partners.json; its output checks come before any work."""

from __future__ import annotations

import base64
import json
import re
import shutil

import numpy as np
import pytest

from denoiser_helpers import random_denoiser_params
from test_gltf import blender_read
from experiments import generate
from mcia import representation as rep
from mcia.data import gltf
from mcia.data.skeleton import NUM_JOINTS, SMPL_JOINT_NAMES
from mcia.diffusion import pretrained
from mcia.diffusion.denoiser import DenoiserConfig

TINY = DenoiserConfig(width=32, blocks=1, heads=2, ffn=64, max_frames=40, num_motion_types=1, dropout=0.0)
STATS01 = rep.NormStats(np.zeros(rep.FEATURE_DIM, np.float32), np.ones(rep.FEATURE_DIM, np.float32))


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory):
    """Four characters, two clips of a tiny random model (the files' plumbing, not the motion's quality)."""
    tmp = tmp_path_factory.mktemp("scene")
    model = pretrained.save_model_file(
        tmp / "tiny.msgpack", pretrained.make_model(TINY, random_denoiser_params(TINY, 40, 0), STATS01, ("salsa",)))
    out = tmp / "scene"
    generate.main(["--characters", "4", "--clips", "2", "--ddim-steps", "1", "--first-clip-steps", "0", "--planner", "random", "--model",
                   str(model), "--out", str(out), "--video", "none"])
    return out


def test_scene_files(scene_dir):
    with np.load(scene_dir / "scene.npz") as z:
        positions, partner, per_clip = z["positions"], z["partner"], int(z["frames_per_clip"])
    assert positions.shape == (4, 2 * per_clip, NUM_JOINTS, 3)
    assert not list(scene_dir.glob("scene.gif")) and len(list(scene_dir.glob("character_*.bvh"))) == 4

    doc, binary = gltf.read_glb(scene_dir / "scene.glb")
    extras = doc["scenes"][0]["extras"]
    assert (extras["characters"], extras["frames"], extras["fps"]) == (4, 2 * per_clip, 30.0)
    assert extras["partners"] == partner.tolist()
    assert [doc["nodes"][i]["name"] for i in doc["scenes"][0]["nodes"]] == ["char_00", "char_01", "char_02", "char_03"]

    table = json.loads((scene_dir / "partners.json").read_text())
    assert [c["first_frame"] for c in table["clips"]] == [0, per_clip]
    for clip, row in zip(table["clips"], partner):
        assert clip["pairs"] == [[a, int(b)] for a, b in enumerate(row) if b > a]

    page = (scene_dir / "scene.html").read_text()
    data = json.loads(re.search(r'<script id="scene-data" type="application/json">(.*?)</script>', page, re.S).group(1))
    q = np.frombuffer(base64.b64decode(data["positions"]), "<u2").reshape(positions.shape)
    np.testing.assert_allclose(np.array(data["origin"]) + q * np.array(data["scale"]), positions, atol=1e-3)
    assert data["partners"] == partner.tolist()


@pytest.mark.skipif(shutil.which("blender") is None, reason="blender not installed (CI installs it)")
def test_blender_reads_the_generated_scene_like_scene_npz(scene_dir, tmp_path):
    with np.load(scene_dir / "scene.npz") as z:
        positions = z["positions"]
    frames = [0, positions.shape[1] // 2 + 3, positions.shape[1] - 1]
    out = blender_read(scene_dir / "scene.glb", frames, tmp_path)
    assert len(out["armatures"]) == 4 and out["fps"] == pytest.approx(30.0)
    assert [out["frame_start"], out["frame_end"]] == [0, positions.shape[1] - 1]
    for f in frames:
        for c in range(4):
            got = np.array([out["heads"][str(f)][c][name] for name in SMPL_JOINT_NAMES])
            got = np.stack([got[:, 0], got[:, 2], -got[:, 1]], axis=-1)  # Blender z-up -> y-up
            np.testing.assert_allclose(got, positions[c, f], atol=0.01)


def test_output_checks_come_first(tmp_path):
    taken = tmp_path / "a_file"
    taken.write_text("keep me")
    missing_model = str(tmp_path / "no_model.msgpack")  # a check after the model load would name this
    with pytest.raises(ValueError, match="--out .*a_file: exists and is not a directory"):
        generate.main(["--out", str(taken), "--model", missing_model])
    assert taken.read_text() == "keep me"
    with pytest.raises(SystemExit):
        generate.main(["--video", "avi", "--out", str(tmp_path / "x"), "--model", missing_model])
    assert not (tmp_path / "x").exists()
