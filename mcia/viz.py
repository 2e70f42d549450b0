"""Pictures (docs/METHOD.md §7): stick-figure animations, the paper's key-frame figures, HD densities and
learning curves.

numpy + matplotlib (Agg) only, so it runs anywhere a result needs looking at. Positions are world
joint positions in metres, y-up, in the 22-joint SMPL layout of ``mcia.data.skeleton``.

The camera is an orthographic oblique projection drawn on plain 2-D axes rather than mplot3d:
with one ``LineCollection`` per character whose segments are replaced every frame, 60 frames of
4 characters render in about a second, where mplot3d re-sorts and redraws everything.
"""

from __future__ import annotations

import csv
import shutil
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import animation  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from PIL import Image  # noqa: E402

from mcia.data.skeleton import BONES, NUM_JOINTS  # noqa: E402

# The paper's figures use red, purple, green and blue for interacting characters.
PALETTE = np.array(
    [
        [0.84, 0.15, 0.16],  # red
        [0.58, 0.40, 0.74],  # purple
        [0.17, 0.63, 0.17],  # green
        [0.12, 0.47, 0.71],  # blue
        [1.00, 0.50, 0.05],  # orange
        [0.09, 0.75, 0.81],  # cyan
        [0.89, 0.47, 0.76],  # pink
        [0.74, 0.74, 0.13],  # olive
        [0.55, 0.34, 0.29],  # brown
    ]
)
GREY = np.array([0.55, 0.55, 0.55])
_BONE_CHILD = np.array([c for c, _ in BONES])
_BONE_PARENT = np.array([p for _, p in BONES])
_HEAD = 15


# ----------------------------------------------------------------------------- validation


def _check_positions(positions) -> np.ndarray:
    """``positions [N, F, 22, 3]`` as float64, or ValueError naming the problem."""
    positions = np.asarray(positions, dtype=np.float64)
    if positions.ndim != 4 or positions.shape[2:] != (NUM_JOINTS, 3):
        raise ValueError(
            f"positions must have shape [characters, frames, {NUM_JOINTS}, 3], "
            f"got {positions.shape}"
        )
    if positions.shape[0] < 1 or positions.shape[1] < 1:
        raise ValueError(f"positions must hold at least one character and frame, got {positions.shape}")
    bad = ~np.isfinite(positions)
    if bad.any():
        n, f, j, _ = np.argwhere(bad)[0]
        raise ValueError(
            f"positions {positions.shape} hold {int(bad.sum())} non-finite values, "
            f"first at character {n}, frame {f}, joint {j}"
        )
    return positions


def _check_groups(groups, frames: int, characters: int) -> np.ndarray:
    """``groups [F, N]`` integer pair ids (-1 = single), or ValueError."""
    groups = np.asarray(groups)
    if groups.shape != (frames, characters):
        raise ValueError(
            f"groups must have shape [frames, characters] = [{frames}, {characters}], "
            f"got {groups.shape}"
        )
    if groups.size and not np.issubdtype(groups.dtype, np.integer):
        if not np.all(np.isfinite(groups)) or np.any(groups != np.round(groups)):
            raise ValueError(f"groups must hold integer pair ids, got dtype {groups.dtype}")
    groups = groups.astype(np.int64)
    if groups.size and groups.min() < -1:
        raise ValueError(f"groups ids must be >= -1 (-1 = single), got min {groups.min()}")
    return groups


def _check_colors(colors, characters: int) -> np.ndarray:
    """``colors [N, 3 or 4]`` in [0, 1] → ``[N, 3]``, or ValueError."""
    colors = np.asarray(colors, dtype=np.float64)
    if colors.ndim != 2 or colors.shape[0] != characters or colors.shape[1] not in (3, 4):
        raise ValueError(f"colors must have shape [{characters}, 3 or 4], got {colors.shape}")
    if np.any(colors < 0) or np.any(colors > 1) or not np.all(np.isfinite(colors)):
        raise ValueError("colors must be RGB(A) values in [0, 1]")
    return colors[:, :3]


# ----------------------------------------------------------------------------- colours


def partner_colors(groups) -> np.ndarray:
    """One colour per current pair: ``groups [F, N]`` → RGBA ``[F, N, 4]``.

    ``groups[f, n]`` is the id of the pair character ``n`` belongs to at frame ``f`` (-1 = single,
    drawn grey). A pair is identified by its members, not its id, so the colour changes exactly
    when partners change, and a pair that meets again gets its old colour back when that colour is
    free. A new pair takes the free palette colour unused for longest, so pairs that coexist never
    share a colour while the palette lasts.
    """
    groups = np.asarray(groups)
    if groups.ndim != 2:
        raise ValueError(f"groups must have shape [frames, characters], got {groups.shape}")
    groups = _check_groups(groups, *groups.shape)
    frames, characters = groups.shape
    rgba = np.ones((frames, characters, 4))
    rgba[..., :3] = GREY
    pair_color: dict[tuple[int, ...], int] = {}
    last_used = np.full(len(PALETTE), -1)
    for f in range(frames):
        # Ordered by members, not ids, so relabelling the pairs changes nothing.
        pairs = sorted(tuple(np.nonzero(groups[f] == g)[0].tolist()) for g in np.unique(groups[f]) if g >= 0)
        taken: set[int] = set()
        # Pairs that continue (or recur) keep their colour first; new ones take what is left.
        for pair in sorted(pairs, key=lambda p: p not in pair_color):
            color = pair_color.get(pair)
            if color is None or color in taken:
                free = [c for c in range(len(PALETTE)) if c not in taken] or list(range(len(PALETTE)))
                color = min(free, key=lambda c: (last_used[c], c))
                pair_color[pair] = color
            taken.add(color)
            last_used[color] = f
            rgba[f, list(pair), :3] = PALETTE[color]
    return rgba


def _lighten(rgb: np.ndarray, saturation: float) -> np.ndarray:
    """Mix towards white: saturation 1 keeps the colour, 0 gives white."""
    return 1.0 - (1.0 - rgb) * saturation


# ----------------------------------------------------------------------------- camera


def _camera_axes(azim: float, elev: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Screen right, screen up and towards-viewer unit vectors in world (y-up) coordinates.

    azim 0 looks along -z, so a character facing +z (the SMPL rest facing) faces the viewer.
    """
    a, e = np.deg2rad(azim), np.deg2rad(elev)
    toward_viewer = np.array([np.sin(a) * np.cos(e), np.sin(e), np.cos(a) * np.cos(e)])
    right = np.array([np.cos(a), 0.0, -np.sin(a)])
    up = np.cross(toward_viewer, right)
    return right, up, toward_viewer


def project(points, azim: float = 30.0, elev: float = 20.0) -> tuple[np.ndarray, np.ndarray]:
    """Orthographic oblique view: points ``[..., 3]`` → screen ``[..., 2]`` and depth ``[...]``.

    Larger depth is nearer the viewer (drawn on top).
    """
    points = np.asarray(points, dtype=np.float64)
    right, up, toward_viewer = _camera_axes(azim, elev)
    return np.stack([points @ right, points @ up], axis=-1), points @ toward_viewer


def _floor_segments(positions: np.ndarray, floor: float, azim: float, elev: float) -> np.ndarray:
    """Projected floor-grid lines ``[lines, 2, 2]`` covering the data's xz extent plus a margin."""
    lo = positions[..., [0, 2]].reshape(-1, 2).min(0) - 0.75
    hi = positions[..., [0, 2]].reshape(-1, 2).max(0) + 0.75
    span = float(np.max(hi - lo))
    step = 0.5 if span <= 12 else float(np.ceil(span / 24))  # at most ~25 lines a side
    lo, hi = np.floor(lo / step) * step, np.ceil(hi / step) * step
    xs, zs = np.arange(lo[0], hi[0] + step / 2, step), np.arange(lo[1], hi[1] + step / 2, step)
    lines = [[[x, floor, lo[1]], [x, floor, hi[1]]] for x in xs]
    lines += [[[lo[0], floor, z], [hi[0], floor, z]] for z in zs]
    return project(np.array(lines), azim, elev)[0]


def _bones(screen: np.ndarray) -> np.ndarray:
    """Screen joints ``[..., 22, 2]`` → bone segments ``[..., 21, 2, 2]``."""
    return np.stack([screen[..., _BONE_CHILD, :], screen[..., _BONE_PARENT, :]], axis=-2)


def _frameless_axes(size: tuple[float, float], dpi: int):
    fig = plt.figure(figsize=size, dpi=dpi)
    ax = fig.add_axes((0.0, 0.0, 1.0, 1.0))
    ax.set_axis_off()
    # The figure has the window's aspect, so an equal-aspect box fills it.
    ax.set_aspect("equal", adjustable="box")
    return fig, ax


def _figure_size(width: float, height: float, long_side: float) -> tuple[float, float]:
    """Figure inches with the window's aspect ratio, long side ``long_side``, clamped to 1:2."""
    aspect = float(np.clip(height / max(width, 1e-6), 0.5, 2.0))
    return (long_side, long_side * aspect) if aspect <= 1 else (long_side / aspect, long_side)


def _gif_palette(colors: np.ndarray, levels: int = 24) -> Image.Image | None:
    """A fixed GIF palette: ramps from white to each drawn colour and to black (``colors [K, 3]``).

    Figures are flat colours anti-aliased against white, so these ramps hold almost every pixel;
    mapping each frame onto them is ~50x cheaper than Pillow's per-frame adaptive quantisation,
    which otherwise dominates the render time. ``None`` (adaptive) when the colours do not fit.
    """
    ramps = max(1, min(levels, 255 // (len(colors) + 1)))
    if ramps < 6:
        return None
    # Pillow maps each 8-level box of RGB space to one entry, so near-whites would take the
    # white background's place: start the ramps clearly off white.
    weights = np.linspace(0.12, 1.0, ramps)[:, None]
    table = [1.0 - (1.0 - c) * weights for c in np.concatenate([colors, np.zeros((1, 3))])]
    table = np.unique(np.round(255 * np.concatenate([np.ones((1, 3)), *table])).astype(np.uint8), axis=0)
    palette = Image.new("P", (1, 1))
    palette.putpalette(table.ravel().tolist())
    return palette


def _smooth(track: np.ndarray, window: int) -> np.ndarray:
    """Moving average along axis 0 with edge padding, so the camera does not jitter."""
    if window <= 1 or len(track) <= 1:
        return track
    pad = window // 2
    padded = np.pad(track, ((pad, window - 1 - pad), (0, 0)), mode="edge")
    kernel = np.ones(window) / window
    return np.stack([np.convolve(padded[:, i], kernel, mode="valid") for i in range(track.shape[1])], 1)


# ----------------------------------------------------------------------------- animation


def animate(positions, path, fps: int = 30, colors=None, groups=None, title: str | None = None,
            max_frames: int | None = None, dpi: int = 80, stride: int = 1, follow: bool = True,
            azim: float = 30.0, elev: float = 20.0, size: float = 6.0) -> Path:
    """Stick-figure animation of ``positions [N, F, 22, 3]`` over a floor grid; returns the file.

    Colours: one per character (``colors [N, 3]`` or the palette), or with ``groups [F, N]`` one
    per current pair (``partner_colors``; singles grey). ``max_frames`` keeps the first frames
    only; ``stride`` renders every stride-th frame at ``fps / stride`` so playback stays real
    time. With ``follow`` the camera window (fixed size: the largest per-frame extent) tracks the
    smoothed centre of the scene's bounding box; otherwise it frames the whole sequence.

    ``.mp4`` is written with ffmpeg when it is installed, otherwise a ``.gif`` beside it with a
    warning; anything else is written as a GIF through Pillow. Pillow merges identical
    consecutive GIF frames, so a motionless stretch comes back as fewer, longer frames.
    """
    positions = _check_positions(positions)
    characters, frames = positions.shape[:2]
    rgba = _character_colors(characters, frames, colors, groups)
    if stride < 1 or fps <= 0 or (max_frames is not None and max_frames < 1):
        raise ValueError(f"need stride >= 1, fps > 0, max_frames >= 1; got {stride}, {fps}, {max_frames}")
    shown = np.arange(0, frames if max_frames is None else min(frames, max_frames), stride)
    positions, rgba = positions[:, shown], rgba[shown]
    path = _animation_path(path)
    floor = float(positions[..., 1].min())
    screen, depth = project(positions, azim, elev)  # [N, T, 22, 2], [N, T, 22]
    centre, half = _camera_window(screen, follow, max(1, int(round(fps / stride))))
    fig, ax = _frameless_axes(_figure_size(2 * half[0], 2 * half[1], size), dpi)
    ax.add_collection(
        LineCollection(_floor_segments(positions, floor, azim, elev), colors="0.82", linewidths=0.6, zorder=0)
    )
    skeletons = [ax.add_collection(LineCollection([], linewidths=2.2, capstyle="round")) for _ in range(characters)]
    heads = [ax.plot([], [], "o", markersize=6)[0] for _ in range(characters)]
    if title:
        fig.text(0.02, 0.97, title, ha="left", va="top", fontsize=10)
    clock = fig.text(0.98, 0.02, "", ha="right", va="bottom", fontsize=8, color="0.4")

    def draw(t: int) -> None:
        order = np.argsort(depth[:, t, 0])  # far characters first
        for rank, n in enumerate(order):
            skeletons[n].set_segments(_bones(screen[n, t]))
            skeletons[n].set_color(rgba[t, n])
            skeletons[n].set_zorder(2 + 2 * rank)
            heads[n].set_data([screen[n, t, _HEAD, 0]], [screen[n, t, _HEAD, 1]])
            heads[n].set_color(rgba[t, n])
            heads[n].set_zorder(3 + 2 * rank)
        ax.set_xlim(centre[t, 0] - half[0], centre[t, 0] + half[0])
        ax.set_ylim(centre[t, 1] - half[1], centre[t, 1] + half[1])
        clock.set_text(f"{shown[t] / fps:5.2f} s")

    _write_animation(fig, draw, len(shown), path, fps / stride, dpi, rgba)
    plt.close(fig)
    return path


def _character_colors(characters: int, frames: int, colors=None, groups=None) -> np.ndarray:
    """``[F, N, 4]`` RGBA per frame and character: by current pair (``groups [F, N]``), the
    given ``colors [N, 3]``, or the palette."""
    if groups is not None:
        return partner_colors(_check_groups(groups, frames, characters))
    rgb = _check_colors(colors, characters) if colors is not None else PALETTE[np.arange(characters) % len(PALETTE)]
    return np.broadcast_to(np.concatenate([rgb, np.ones((characters, 1))], 1), (frames, characters, 4))


def _animation_path(path) -> Path:
    """The file an animation goes to (a GIF beside a requested MP4 when ffmpeg is missing)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".mp4" and shutil.which("ffmpeg") is None:
        warnings.warn(f"ffmpeg not found; writing {path.with_suffix('.gif')} instead of {path}")
        return path.with_suffix(".gif")
    if path.suffix.lower() not in (".gif", ".mp4"):
        raise ValueError(f"animation path must end in .gif or .mp4, got {path}")
    return path


def _camera_window(screen: np.ndarray, follow: bool, smooth_frames: int, margin: float = 0.4):
    """Per-frame view centre ``[T, 2]`` and half size ``[2]`` of projected ``screen [N, T, 22, 2]``:
    a fixed-size window following the smoothed centre, or one framing the whole sequence."""
    lo, hi = screen.min(axis=(0, 2)), screen.max(axis=(0, 2))  # [T, 2]
    if follow:
        return _smooth((lo + hi) / 2, smooth_frames), (hi - lo).max(0) / 2 + margin
    a, b = lo.min(0), hi.max(0)
    return np.broadcast_to((a + b) / 2, lo.shape), (b - a) / 2 + margin


def _write_animation(fig, draw, frames: int, path: Path, fps: float, dpi: int, rgba: np.ndarray) -> None:
    """Render ``draw(t)`` for each frame into ``path``: MP4 through ffmpeg, else a GIF quantised to
    the characters' colours."""
    if path.suffix.lower() == ".mp4":
        writer = animation.FFMpegWriter(fps=fps)
        with writer.saving(fig, str(path), dpi):
            for t in range(frames):
                draw(t)
                writer.grab_frame()
        return
    palette = _gif_palette(np.unique(rgba[..., :3].reshape(-1, 3), axis=0))
    images = []
    for t in range(frames):
        draw(t)
        fig.canvas.draw()
        frame = Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3])
        images.append(frame.quantize(palette=palette, dither=Image.Dither.NONE) if palette is not None else frame)
    # GIF times are centiseconds: round the clock, not each frame, so 30 fps stays 30 fps.
    clock_cs = np.round(np.arange(len(images) + 1) * 100 / fps)
    durations = (10 * np.maximum(np.diff(clock_cs), 1)).astype(int).tolist()
    images[0].save(path, save_all=True, append_images=images[1:], duration=durations, loop=0)


# ----------------------------------------------------------------------------- key frames


def _transition_characters(groups: np.ndarray, first: int, last: int) -> np.ndarray:
    """Characters whose set of partners changes between frames ``first`` and ``last``: [N] bool."""
    window = groups[first : last + 1]  # [T, N]
    same = (window[:, :, None] == window[:, None, :]) & (window[:, :, None] >= 0)  # [T, N, N]
    return np.any(same != same[:1], axis=(0, 2))


def _highlighted(characters: int, total: int, frames: np.ndarray, highlight=None, groups=None) -> np.ndarray:
    """``[N]`` bool: the characters a key-frame figure colours (see :func:`keyframe_figure`)."""
    if highlight is not None:
        highlight = np.asarray(highlight)
        if highlight.dtype == bool:
            if highlight.shape != (characters,):
                raise ValueError(f"highlight mask must have shape [{characters}], got {highlight.shape}")
            return highlight
        if highlight.size and (highlight.min() < 0 or highlight.max() >= characters):
            raise ValueError(f"highlight indices must lie in [0, {characters}), got {highlight.tolist()}")
        mask = np.zeros(characters, bool)
        mask[highlight.astype(int).ravel()] = True
        return mask
    if groups is not None:
        mask = _transition_characters(_check_groups(groups, total, characters), int(frames.min()), int(frames.max()))
        if mask.any():
            return mask
    return np.ones(characters, bool)


def keyframe_figure(positions, path, frames: Sequence[int], highlight=None, colors=None, groups=None,
                    title: str | None = None, dpi: int = 120, azim: float = 30.0, elev: float = 20.0,
                    size: float = 8.0, min_saturation: float = 0.2) -> Path:
    """The paper's key-frame picture (Fig. 1, 7-10): poses at ``frames`` overlaid in one PNG.

    Earlier frames are drawn lighter (mixed towards white, from ``min_saturation`` to full
    colour), later ones on top. ``highlight`` (character indices or an ``[N]`` bool mask) are in
    colour, the rest grey; without it, ``groups [F, N]`` picks the characters whose partners change
    within ``frames[0]..frames[-1]`` (the ones a transition involves), and with neither everyone
    is coloured. A character keeps one colour in all frames (``colors [N, 3]``, or the palette in
    order of the highlighted characters: red, purple, green, blue, ...).
    """
    positions = _check_positions(positions)
    characters, total = positions.shape[:2]
    frames = np.asarray(frames)
    if frames.ndim != 1 or frames.size == 0 or not np.issubdtype(frames.dtype, np.integer):
        raise ValueError(f"frames must be a non-empty sequence of frame indices, got {frames!r}")
    if frames.min() < 0 or frames.max() >= total:
        raise ValueError(f"frames must lie in [0, {total}), got {frames.tolist()}")
    mask = _highlighted(characters, total, frames, highlight, groups)
    if colors is not None:
        base = _check_colors(colors, characters)
    else:
        base = np.empty((characters, 3))
        base[mask] = PALETTE[np.arange(int(mask.sum())) % len(PALETTE)]
    base = np.where(mask[:, None], base, GREY)

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    shown = positions[:, np.sort(frames)]  # earlier first
    screen, depth = project(shown, azim, elev)  # [N, K, 22, 2], [N, K, 22]
    lo, hi = screen.min(axis=(0, 1, 2)) - 0.4, screen.max(axis=(0, 1, 2)) + 0.4
    fig, ax = _frameless_axes(_figure_size(*(hi - lo), size), dpi)
    ax.add_collection(
        LineCollection(
            _floor_segments(shown, float(shown[..., 1].min()), azim, elev), colors="0.85", linewidths=0.6, zorder=0
        )
    )
    keys = shown.shape[1]
    for k in range(keys):
        saturation = 1.0 if keys == 1 else min_saturation + (1 - min_saturation) * k / (keys - 1)
        order = np.argsort(depth[:, k, 0])
        for rank, n in enumerate(order):
            color = _lighten(base[n], saturation)
            z = 1 + k * 2 * characters + 2 * rank
            ax.add_collection(
                LineCollection(_bones(screen[n, k]), colors=[color], linewidths=2.4, capstyle="round", zorder=z)
            )
            ax.plot(*screen[n, k, _HEAD], "o", color=color, markersize=6, zorder=z + 1)
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    if title:
        fig.text(0.02, 0.98, title, ha="left", va="top", fontsize=11)
    fig.savefig(path, dpi=dpi, facecolor="white")
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------- plots


def plot_densities(series: Mapping[str, np.ndarray], path, xlabel: str = "hip distance (m)", bins: int = 50) -> Path:
    """Density histograms of several value sets on shared bins (paper Fig. 6); PNG."""
    if not series:
        raise ValueError("series must hold at least one named array")
    arrays = {}
    for name, values in series.items():
        values = np.asarray(values, dtype=np.float64).ravel()
        values = values[np.isfinite(values)]
        if values.size == 0:
            raise ValueError(f"series {name!r} holds no finite values")
        arrays[name] = values
    edges = np.histogram_bin_edges(np.concatenate(list(arrays.values())), bins=bins)
    binned = {f"{name} (n={values.size})": (edges, np.histogram(values, bins=edges)[0])
              for name, values in arrays.items()}
    return plot_binned_densities(binned, path, xlabel=xlabel)


def plot_binned_densities(series: Mapping[str, tuple[np.ndarray, np.ndarray]], path,
                          xlabel: str = "hip distance (m)", xmax: float | None = None) -> Path:
    """Densities of already-binned counts (``{name: (edges [B + 1], counts [B])}``), e.g. the
    hip-distance histograms a batched evaluation returns (paper Fig. 6); PNG."""
    if not series:
        raise ValueError("series must hold at least one named (edges, counts) pair")
    fig, ax = plt.subplots(figsize=(5, 3.5), dpi=120)
    for i, (name, (edges, counts)) in enumerate(series.items()):
        edges, counts = np.asarray(edges, np.float64), np.asarray(counts, np.float64)
        if edges.shape != (counts.size + 1,):
            raise ValueError(f"series {name!r}: {edges.size} edges for {counts.size} counts (need counts + 1)")
        total = counts.sum()
        if not np.isfinite(total) or total <= 0:
            raise ValueError(f"series {name!r} holds no samples")
        density = counts / (total * np.diff(edges))
        color = PALETTE[(i + 3) % len(PALETTE)]  # blue first
        ax.stairs(density, edges, label=name, color=color, linewidth=1.6)
        ax.stairs(density, edges, color=color, alpha=0.15, fill=True)
    if xmax is not None:
        ax.set_xlim(0, xmax)
    ax.set_xlabel(xlabel)
    ax.set_ylabel("density")
    ax.legend(frameon=False)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def plot_histogram_comparison(
    values_a, values_b, path, labels: tuple[str, str] = ("samples", "data"), xlabel: str = "hip distance (m)", bins: int = 50
) -> Path:
    """Density histograms of two value sets, e.g. partner hip distance of samples vs data; PNG."""
    if len(labels) != 2:
        raise ValueError(f"labels must name both value sets, got {labels!r}")
    return plot_densities({labels[0]: values_a, labels[1]: values_b}, path, xlabel=xlabel, bins=bins)


def read_columns(path) -> dict[str, np.ndarray]:
    """A CSV file with a header row → ``{column: float array}``; empty or non-numeric cells → NaN."""
    with open(path, newline="") as handle:
        rows = list(csv.reader(handle))
    if not rows:
        raise ValueError(f"{path}: empty CSV, expected a header row")
    header, body = rows[0], rows[1:]

    def number(cell: str) -> float:
        try:
            return float(cell)
        except ValueError:
            return float("nan")

    return {
        name: np.array([number(row[i]) if i < len(row) else np.nan for row in body]) for i, name in enumerate(header)
    }


def plot_curves(
    table,
    path,
    x: str | None,
    ys: str | Sequence[str],
    title: str | None = None,
    logy: bool = False,
    xlabel: str | None = None,
    ylabel: str | None = None,
) -> Path:
    """Learning / loss curves: columns ``ys`` of ``table`` against column ``x``; PNG.

    ``table`` is a mapping of column name → values (a CSV file path is read with
    ``read_columns``); ``x=None`` plots against the row index. NaN cells (metrics logged only
    sometimes) are skipped per curve; with ``logy`` non-positive values are skipped too.
    """
    if isinstance(table, (str, Path)):
        table = read_columns(table)
    ys = [ys] if isinstance(ys, str) else list(ys)
    missing = [name for name in ([x] if x is not None else []) + ys if name not in table]
    if missing or not ys:
        raise ValueError(f"columns {missing} not in table (has {sorted(table)})" if missing else "ys is empty")
    columns = {name: np.asarray(table[name], dtype=np.float64).ravel() for name in ys}
    xs = np.asarray(table[x], dtype=np.float64).ravel() if x is not None else None
    fig, ax = plt.subplots(figsize=(5.5, 3.5), dpi=120)
    for i, name in enumerate(ys):
        values = columns[name]
        along = np.arange(values.size, dtype=np.float64) if xs is None else xs
        if along.shape != values.shape:
            raise ValueError(f"column {name!r} has {values.size} values but x has {along.size}")
        keep = np.isfinite(values) & np.isfinite(along) & ((values > 0) if logy else True)
        ax.plot(along[keep], values[keep], label=name, color=PALETTE[(i + 3) % len(PALETTE)], linewidth=1.4)
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel or x or "step")
    if ylabel:
        ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    if len(ys) > 1:
        ax.legend(frameon=False)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return path


def partner_groups(partner: np.ndarray, frames_per_clip: int) -> np.ndarray:
    """Per-frame pair ids ``[F, N]`` for the animation (-1 single) from per-clip partners ``[T, N]``."""
    idx = np.arange(partner.shape[1])
    ids = np.where(partner >= 0, np.minimum(idx[None], partner), -1)
    return np.repeat(ids, frames_per_clip, axis=0)


def transition_keyframes(episodes, method_label: str, out: Path, seed_index: int = 0) -> Path | None:
    """Paper Fig. 7 style: the first re-grouping of one episode, characters that change partner in colour."""
    pos = np.asarray(episodes.positions[seed_index])  # [T, C, w, 22, 3]
    partner = np.asarray(episodes.partner[seed_index])
    real = np.asarray(episodes.real[seed_index]) > 0
    t, c, w = pos.shape[:3]
    world = np.moveaxis(pos, 1, 0).reshape(c, t * w, 22, 3)[real]
    partner = partner[:, real]
    groups = partner_groups(partner, w)
    changed = np.nonzero((partner[1:] != partner[:-1]).any(axis=1))[0]
    seam = (int(changed[0]) + 1) * w if len(changed) else w
    frames = [max(0, seam - 20), max(0, seam - 10), seam, min(t * w - 1, seam + 10), min(t * w - 1, seam + 25)]
    return keyframe_figure(world, out, frames, groups=groups,
                           title=f"{method_label}: a transition (frames {frames[0]}–{frames[-1]})")
