"""scene.html: the palette, the embedded data, and the page itself in headless Chromium."""

from __future__ import annotations

import base64
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mcia import viewer
from mcia.data import export
from mcia.data.skeleton import NUM_JOINTS, SMPL_PARENTS

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome") if shutil.which(n)), None)
SIZE = (640, 400)


def rgb(hex_colour: str) -> np.ndarray:
    return np.array([int(hex_colour[i:i + 2], 16) for i in (1, 3, 5)], float)


def standing(frames: int, x: float, z: float) -> np.ndarray:
    """A T-pose body at ``(x, z)``, pelvis 0.95 m up, ``[frames, 22, 3]``."""
    body = np.zeros((NUM_JOINTS, 3))
    body[0] = [0.0, 0.95, 0.0]
    offsets = export.REST_DIRECTIONS * 0.18
    for j in range(1, NUM_JOINTS):
        body[j] = body[SMPL_PARENTS[j]] + offsets[j]
    return np.broadcast_to(body + np.array([x, 0.0, z]), (frames, NUM_JOINTS, 3)).copy()


def walking_scene():
    """Three characters, two clips of 30 frames; character 0 walks 1.2 m along +x in clip 0.

    Clip 0: 0 alone, 1+2 a pair. Clip 1: 0+1 a pair, 2 alone.
    """
    frames = 60
    positions = np.stack([standing(frames, -1.5, 0.0), standing(frames, 0.3, 0.0), standing(frames, 1.5, 0.5)])
    positions[0, :, :, 0] += np.minimum(np.arange(frames), 29)[:, None] / 29 * 1.2
    return positions, np.array([[-1, 2, 1], [1, 0, -1]])


def test_palette_stays_distinct_for_64():
    palette = viewer.pair_palette(64)
    lab = viewer.srgb_to_lab(np.stack([viewer.rgb_unit(c) for c in palette]))
    distance = np.linalg.norm(lab[:, None] - lab[None], axis=-1) + np.eye(64) * 1e9
    assert distance.min() > 12  # CIELAB; ~2.3 is a just-noticeable difference
    assert lab[:, 0].min() > 50  # light enough for the dark background
    grey = viewer.srgb_to_lab(viewer.rgb_unit(viewer.SINGLE_COLOUR))
    assert np.linalg.norm(lab - grey, axis=-1).min() > 12
    assert viewer.pair_palette(8) == palette[:8]  # a scene's colours do not depend on its size


def test_quantize_is_sub_millimetre():
    positions = np.random.default_rng(0).uniform(-15, 15, (4, 10, NUM_JOINTS, 3))
    q, origin, scale = viewer.quantize(positions)
    assert q.dtype == np.uint16
    assert np.abs(origin + q * scale - positions).max() < 5e-4


def test_page_embeds_the_scene():
    positions, partners = walking_scene()
    page = viewer.scene_page(positions, partners, 30, title="walk <test>")
    assert "<title>walk &lt;test&gt;</title>" in page and "OrbitControls" in page
    assert not re.search(r"<script[^>]+src=|https?://(?!www\.w3\.org)", page.split("/*THREE", 1)[0])  # no fetches
    block = re.search(r'<script id="scene-data" type="application/json">(.*?)</script>', page, re.S).group(1)
    data = json.loads(block)
    assert (data["characters"], data["frames"], data["frames_per_clip"]) == (3, 60, 30)
    assert data["partners"] == partners.tolist()
    q = np.frombuffer(base64.b64decode(data["positions"]), "<u2").reshape(3, 60, NUM_JOINTS, 3)
    np.testing.assert_allclose(np.array(data["origin"]) + q * np.array(data["scale"]), positions, atol=1e-3)


def test_bad_input_is_named():
    positions, partners = walking_scene()
    with pytest.raises(ValueError, match="partners must be"):
        viewer.scene_page(positions, partners[:, :2], 30)
    with pytest.raises(ValueError, match="2 clips of 25 frames"):
        viewer.scene_page(positions, partners, 25)
    with pytest.raises(ValueError, match="non-finite"):
        viewer.scene_page(positions * np.nan, partners, 30)


def chromium(tmp_path: Path, url: str, mode: list[str], budget_ms: int = 2000) -> subprocess.CompletedProcess:
    """Chromium headless on ``url`` for ``budget_ms`` of virtual time (the page's clock)."""
    profile = tmp_path / f"profile{len(list(tmp_path.glob('profile*')))}"  # a fresh profile every run
    args = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader", "--disable-quic",
            "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
            f"--user-data-dir={profile}", f"--window-size={SIZE[0]},{SIZE[1] + 48}", "--hide-scrollbars",
            f"--virtual-time-budget={budget_ms}", *mode, url]
    proc = subprocess.run(args, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def body_attributes(dom: str) -> dict[str, str]:
    tag = re.search(r"<body([^>]*)>", dom).group(1)
    return {k: v.replace("&quot;", '"') for k, v in re.findall(r'data-([a-z-]+)="([^"]*)"', tag)}


def project(view_projection: list[float], points: np.ndarray) -> np.ndarray:
    """three.js's column-major view-projection applied to ``[n, 3]`` -> canvas pixels ``[n, 2]``."""
    m = np.array(view_projection).reshape(4, 4).T
    clip = np.concatenate([points, np.ones((len(points), 1))], axis=1) @ m.T
    ndc = clip[:, :3] / clip[:, 3:]
    return np.stack([(ndc[:, 0] + 1) / 2 * SIZE[0], (1 - ndc[:, 1]) / 2 * SIZE[1]], axis=1)


def pixels_of(image: np.ndarray, colour: str, tolerance: float = 12.0) -> np.ndarray:
    """``[n, 2]`` (x, y) of the canvas pixels within ``tolerance`` of ``colour``."""
    canvas = image[: SIZE[1], : SIZE[0], :3].astype(float)
    ys, xs = np.nonzero(np.linalg.norm(canvas - rgb(colour), axis=-1) < tolerance)
    return np.stack([xs, ys], axis=1)


@pytest.mark.skipif(CHROMIUM is None, reason="chromium not installed (CI installs it)")
def test_page_in_headless_chromium(tmp_path):
    positions, partners = walking_scene()
    page = tmp_path / "scene.html"
    viewer.write_scene_html(page, positions, partners, 30)
    url = f"{page.as_uri()}?size={SIZE[0]}x{SIZE[1]}"

    attrs = body_attributes(chromium(tmp_path, url + "&frame=12", ["--dump-dom"]).stdout)
    assert attrs["ready"] == "1" and json.loads(attrs["errors"]) == []
    assert (attrs["frame"], attrs["clip"]) == ("12", "0")  # opened paused at the asked frame
    assert json.loads(attrs["canvas"]) == list(SIZE)
    # Without ?frame it plays: the frames its playback advanced (data-played, loops included; the
    # frame itself can be back at 0 after a loop: once seen in a full suite with 2 s of virtual time
    # and this 2 s scene). More virtual time leaves room for the animation frames on loaded cores.
    playing = body_attributes(chromium(tmp_path, url, ["--dump-dom"], budget_ms=4000).stdout)
    assert json.loads(playing["errors"]) == [] and float(playing.get("played", 0)) > 0
    view_projection = json.loads(attrs["view-projection"])

    shots = {}
    for frame in (0, 29, 45):
        path = tmp_path / f"frame{frame}.png"
        chromium(tmp_path, f"{url}&frame={frame}", [f"--screenshot={path}"])
        shots[frame] = np.asarray(Image.open(path).convert("RGB"))
    assert np.abs(shots[0].astype(int) - shots[29].astype(int)).sum() > 0  # the frames differ

    palette = viewer.pair_palette(3)
    for frame in (0, 29):  # character 0 alone (grey): where the data puts it
        seen = pixels_of(shots[frame], viewer.SINGLE_COLOUR).mean(axis=0)
        expected = project(view_projection, positions[0, frame]).mean(axis=0)
        assert np.linalg.norm(seen - expected) < 12, (frame, seen, expected)
    moved = pixels_of(shots[29], viewer.SINGLE_COLOUR).mean(0) - pixels_of(shots[0], viewer.SINGLE_COLOUR).mean(0)
    expected = project(view_projection, positions[0, 29]).mean(0) - project(view_projection, positions[0, 0]).mean(0)
    assert np.linalg.norm(expected) > 50 and np.linalg.norm(moved - expected) < 10
    # Colours follow the partner table: 1+2 in clip 0 (colour 1), 0+1 in clip 1 (colour 0).
    assert len(pixels_of(shots[0], palette[1])) > 100 and len(pixels_of(shots[0], palette[0])) == 0
    assert len(pixels_of(shots[45], palette[0])) > 100 and len(pixels_of(shots[45], palette[1])) == 0
    alone = pixels_of(shots[45], viewer.SINGLE_COLOUR).mean(0)  # now character 2
    assert np.linalg.norm(alone - project(view_projection, positions[2, 45]).mean(0)) < 12
