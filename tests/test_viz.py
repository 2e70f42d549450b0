"""Pictures: files are written, GIFs hold the frames, key frames colour only the highlighted."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from mcia import viz
from mcia.data.skeleton import NUM_JOINTS

# A T-pose-ish body facing +z with its left side at +x, pelvis 0.95 m up (metres, y-up).
TPOSE = np.array(
    [
        [0.00, 0.95, 0.00], [0.09, 0.88, 0.00], [-0.09, 0.88, 0.00], [0.00, 1.05, 0.00],
        [0.10, 0.50, 0.02], [-0.10, 0.50, 0.02], [0.00, 1.18, 0.00], [0.10, 0.08, -0.02],
        [-0.10, 0.08, -0.02], [0.00, 1.30, 0.00], [0.10, 0.02, 0.12], [-0.10, 0.02, 0.12],
        [0.00, 1.48, 0.00], [0.07, 1.42, 0.00], [-0.07, 1.42, 0.00], [0.00, 1.62, 0.03],
        [0.18, 1.42, 0.00], [-0.18, 1.42, 0.00], [0.45, 1.42, 0.00], [-0.45, 1.42, 0.00],
        [0.70, 1.42, 0.00], [-0.70, 1.42, 0.00],
    ]
)
PAIRS = np.array([[0, 0, 1, 1]] * 4 + [[0, 1, 1, 0]] * 4)  # [8 frames, 4 characters]: a regrouping


def scene(characters: int = 4, frames: int = 8, xs=(-3.0, -2.2, 2.2, 3.0)) -> np.ndarray:
    """``[characters, frames, 22, 3]``: T-poses at x = xs walking along z, arms waving."""
    t = np.arange(frames) / 30.0
    out = np.tile(TPOSE, (characters, frames, 1, 1))
    out[..., 0] += np.asarray(xs[:characters])[:, None, None]
    out[..., 2] += 0.8 * t[None, :, None]
    out[:, :, 20:22, 1] += 0.3 * np.sin(8 * t)[None, :, None]  # wrists move, so no two frames match
    return out


def saturated_columns(path) -> np.ndarray:
    """Column index of every clearly coloured pixel (HSV saturation > 0.35, not too light)."""
    hsv = np.asarray(Image.open(path).convert("RGB").convert("HSV"), dtype=np.float64) / 255.0
    return np.nonzero((hsv[..., 1] > 0.35) & (hsv[..., 2] > 0.2))[1]


def grey_dark_columns(path) -> np.ndarray:
    """Column index of every unsaturated pixel dark enough to be a grey figure, not the floor grid."""
    rgb = np.asarray(Image.open(path).convert("RGB"), dtype=np.float64) / 255.0
    return np.nonzero((np.ptp(rgb, axis=-1) < 0.05) & (rgb.mean(-1) < 0.65))[1]


def test_animate_gif_has_every_frame(tmp_path):
    out = viz.animate(scene(), tmp_path / "scene.gif", groups=PAIRS, title="4 dancers")
    assert out == tmp_path / "scene.gif" and out.stat().st_size > 0
    with Image.open(out) as gif:
        assert gif.n_frames == 8
        first = np.asarray(gif.convert("RGB"), dtype=np.float64) / 255
        durations = [gif.info["duration"]]
        for f in range(1, 8):
            gif.seek(f)
            durations.append(gif.info["duration"])
        last = np.asarray(gif.convert("RGB"), dtype=np.float64) / 255
    assert 8 * 1000 / 30 - 10 <= sum(durations) <= 8 * 1000 / 30 + 10  # real time at 30 fps

    def shows(image, color):
        return np.sum(np.abs(image - color).max(-1) < 0.06) > 50

    # Pairs (0, 1), (2, 3) first, then (0, 3), (1, 2) in two colours no pair had before.
    rgba = viz.partner_colors(PAIRS)
    assert shows(first, rgba[0, 0, :3]) and shows(first, rgba[0, 2, :3])
    assert not shows(first, rgba[7, 0, :3]) and not shows(first, rgba[7, 1, :3])
    assert shows(last, rgba[7, 0, :3]) and shows(last, rgba[7, 1, :3])
    assert not shows(last, rgba[0, 0, :3]) and not shows(last, rgba[0, 2, :3])


def test_animate_max_frames_and_stride(tmp_path):
    out = viz.animate(scene(frames=12), tmp_path / "short.gif", max_frames=10, stride=2, follow=False)
    with Image.open(out) as gif:
        assert gif.n_frames == 5


def test_animate_mp4_without_ffmpeg_falls_back_to_gif(tmp_path, monkeypatch):
    monkeypatch.setattr(viz.shutil, "which", lambda name: None)
    with pytest.warns(UserWarning, match="ffmpeg"):
        out = viz.animate(scene(characters=2, frames=3), tmp_path / "clip.mp4")
    assert out.suffix == ".gif" and out.exists()
    with Image.open(out) as gif:
        assert gif.n_frames == 3


def test_partner_colors_follow_partners():
    rgba = viz.partner_colors(PAIRS)
    assert rgba.shape == (8, 4, 4)
    # Partners share a colour, coexisting pairs differ.
    np.testing.assert_array_equal(rgba[0, 0], rgba[0, 1])
    assert not np.allclose(rgba[0, 0], rgba[0, 2])
    # After the regrouping 0 dances with 3: new pairs, new colours, still distinct.
    np.testing.assert_array_equal(rgba[5, 0], rgba[5, 3])
    assert not np.allclose(rgba[5, 0], rgba[3, 0]) and not np.allclose(rgba[5, 0], rgba[5, 1])
    # Ids do not matter, members do: relabelling the pairs leaves the colours alone.
    np.testing.assert_array_equal(viz.partner_colors(1 - PAIRS), rgba)
    singles = viz.partner_colors(np.array([[0, 0, -1]]))
    np.testing.assert_allclose(singles[0, 2, :3], viz.GREY)


def test_keyframes_colour_only_the_highlighted(tmp_path):
    positions, frames = scene(), [0, 3, 7]
    left = viz.keyframe_figure(positions, tmp_path / "left.png", frames, highlight=[0, 1])
    right = viz.keyframe_figure(positions, tmp_path / "right.png", frames, highlight=[2, 3])
    grey = viz.keyframe_figure(positions, tmp_path / "grey.png", frames, highlight=[])
    width = Image.open(left).width
    assert saturated_columns(grey).size == 0  # nobody highlighted: no colour anywhere
    assert grey_dark_columns(grey).size > 500  # ... but the grey figures are drawn
    cols_left, cols_right = saturated_columns(left), saturated_columns(right)
    assert cols_left.size > 500 and cols_right.size > 500
    # Characters 0, 1 stand at x < 0 (screen left): colour there only, the others grey.
    assert cols_left.max() < width / 2 < cols_right.min()
    assert np.median(grey_dark_columns(left)) > width / 2


def test_keyframes_from_groups_highlight_the_transition(tmp_path):
    pairs = np.array([[0, 0, 1, -1]] * 4 + [[0, 1, 1, -1]] * 4)  # 1 leaves 0 for 2; 3 stays alone
    colours = viz.keyframe_figure(scene(), tmp_path / "groups.png", [0, 7], groups=pairs)
    assert colours.stat().st_size > 0
    # Characters 0, 1, 2 take part; 3 (rightmost) is grey: the grey lies right of all colour.
    cols, grey = saturated_columns(colours), grey_dark_columns(colours)
    assert cols.size > 500 and grey.size > 500
    assert np.median(grey) > np.percentile(cols, 99)
    assert viz._transition_characters(pairs, 0, 7).tolist() == [True, True, True, False]


def test_earlier_keyframes_are_lighter(tmp_path):
    positions = scene(characters=1, frames=8, xs=(0.0,))
    positions[0, :, :, 0] += np.linspace(-2, 2, 8)[:, None]  # the one character walks along x
    out = viz.keyframe_figure(positions, tmp_path / "ramp.png", [0, 7], highlight=[0])
    hsv = np.asarray(Image.open(out).convert("RGB").convert("HSV"), dtype=np.float64) / 255.0
    figure = hsv[..., 1] > 0.08
    cols = np.nonzero(figure)[1]
    half = (cols.min() + cols.max()) / 2
    early = hsv[..., 1][figure & (np.arange(hsv.shape[1]) < half)]
    late = hsv[..., 1][figure & (np.arange(hsv.shape[1]) >= half)]
    assert np.median(early) < 0.5 * np.median(late)


@pytest.mark.parametrize(
    "shape", [(8, NUM_JOINTS, 3), (2, 8, 21, 3), (2, 8, NUM_JOINTS, 2), (0, 8, NUM_JOINTS, 3)]
)
def test_bad_shapes_raise(tmp_path, shape):
    with pytest.raises(ValueError, match=r"shape|at least one"):
        viz.animate(np.zeros(shape), tmp_path / "x.gif")
    with pytest.raises(ValueError, match=r"shape|at least one"):
        viz.keyframe_figure(np.zeros(shape), tmp_path / "x.png", [0])


def test_bad_values_raise(tmp_path):
    positions = scene(characters=2, frames=3)
    positions[1, 2, 5, 1] = np.nan
    with pytest.raises(ValueError, match=r"non-finite.*character 1, frame 2, joint 5"):
        viz.animate(positions, tmp_path / "x.gif")
    with pytest.raises(ValueError, match=r"groups.*\[3, 2\].*\(3, 3\)"):
        viz.animate(scene(characters=2, frames=3), tmp_path / "x.gif", groups=np.zeros((3, 3), int))
    with pytest.raises(ValueError, match=r"frames must lie"):
        viz.keyframe_figure(scene(characters=2, frames=3), tmp_path / "x.png", [0, 3])
    with pytest.raises(ValueError, match=r"colors.*\[2, 3 or 4\]"):
        viz.keyframe_figure(scene(characters=2, frames=3), tmp_path / "x.png", [0], colors=np.ones((3, 3)))
    with pytest.raises(ValueError, match=r"\.gif or \.mp4"):
        viz.animate(scene(characters=2, frames=3), tmp_path / "x.png")


def test_histogram_and_curves(tmp_path):
    rng = np.random.default_rng(0)
    hist = viz.plot_histogram_comparison(
        rng.normal(1.0, 0.2, 500), rng.normal(1.2, 0.3, 400), tmp_path / "hd.png", labels=("ours", "data"),
        xlabel="hip distance (m)", bins=30,
    )
    assert hist.stat().st_size > 0
    with pytest.raises(ValueError, match="no finite"):
        viz.plot_histogram_comparison([np.nan], [1.0], tmp_path / "bad.png")

    csv_path = tmp_path / "log.csv"
    csv_path.write_text("step,loss,eval\n0,1.0,\n1,0.5,0.7\n2,0.25,\n3,0.125,0.3\n")
    columns = viz.read_columns(csv_path)
    np.testing.assert_allclose(columns["loss"], [1.0, 0.5, 0.25, 0.125])
    assert np.isnan(columns["eval"][0]) and columns["eval"][1] == 0.7
    curves = viz.plot_curves(csv_path, tmp_path / "loss.png", x="step", ys=["loss", "eval"], title="t", logy=True)
    assert curves.stat().st_size > 0
    with pytest.raises(ValueError, match="columns"):
        viz.plot_curves(columns, tmp_path / "x.png", x="step", ys="missing")
