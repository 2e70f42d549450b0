"""A scene as one self-contained web page (``scene.html``): three.js inlined, no network at view time.

The page plays the scene with a timeline slider, play/pause (or the space bar), a speed menu,
an orbit camera (drag, scroll), a floor grid, and each pair in its own colour as the partner
table changes; the status line shows the frame, the clip and the time. ``scene.html?frame=N``
opens paused at frame N.

The positions travel as uint16 per axis over the scene's bounding box (sub-millimetre steps for
a scene 30 m across), base64 in a JSON block: a third of float32 text, and exact enough to see.
three.js is vendored as one minified bundle (``three.bundle.min.js``, MIT, ``THREE_LICENSE``;
how it was built: ``BUILD.md``).
"""

from __future__ import annotations

import base64
import colorsys
import json
import os
from pathlib import Path

import numpy as np

from mcia.data.skeleton import FPS, NUM_JOINTS, SMPL_PARENTS

HERE = Path(__file__).resolve().parent
TEMPLATE = HERE / "scene.html"
THREE_BUNDLE = HERE / "three.bundle.min.js"
SINGLE_COLOUR = "#8a8f99"


def srgb_to_lab(rgb: np.ndarray) -> np.ndarray:
    """sRGB in [0, 1] ``[..., 3]`` -> CIELAB (D65) ``[..., 3]``: distances there track what eyes tell apart."""
    linear = np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)
    xyz = linear @ np.array([[0.4124, 0.3576, 0.1805], [0.2126, 0.7152, 0.0722], [0.0193, 0.1192, 0.9505]]).T
    xyz = xyz / np.array([0.95047, 1.0, 1.08883])
    f = np.where(xyz > (6 / 29) ** 3, np.cbrt(xyz), xyz / (3 * (6 / 29) ** 2) + 4 / 29)
    return np.stack([116 * f[..., 1] - 16, 500 * (f[..., 0] - f[..., 1]), 200 * (f[..., 1] - f[..., 2])], axis=-1)


def pair_palette(n: int) -> list[str]:
    """``n`` colours (``#rrggbb``) as far apart as a greedy farthest-point pick in CIELAB gets them.

    Candidates: saturated hues at three lightness levels, light enough for the dark background
    and away from the grey of a character without a partner. Pair ``(a, b)`` takes colour
    ``min(a, b)``, so ``n`` = the number of characters keeps every pair of a scene distinct.
    """
    hues = np.arange(72) / 72
    cands = np.array([colorsys.hls_to_rgb(h, l, s) for h in hues for l in (0.45, 0.6, 0.75) for s in (0.65, 1.0)])
    lab = srgb_to_lab(cands)
    keep = lab[:, 0] > 50  # L*: readable on the dark background
    cands, lab = cands[keep], lab[keep]
    grey = srgb_to_lab(rgb_unit(SINGLE_COLOUR))
    # Start from a clear red; then each next colour is the candidate farthest from all chosen.
    chosen = [int(np.argmin(np.linalg.norm(cands - np.array([0.9, 0.25, 0.25]), axis=-1)))]
    nearest = np.minimum(np.linalg.norm(lab - lab[chosen[0]], axis=-1), np.linalg.norm(lab - grey, axis=-1))
    while len(chosen) < n:
        k = int(np.argmax(nearest))
        chosen.append(k)
        nearest = np.minimum(nearest, np.linalg.norm(lab - lab[k], axis=-1))
    return ["#{:02x}{:02x}{:02x}".format(*(round(255 * v) for v in cands[k])) for k in chosen]


def rgb_unit(colour: str) -> np.ndarray:
    """``#rrggbb`` -> ``[3]`` in [0, 1]."""
    return np.array([int(colour[i:i + 2], 16) / 255 for i in (1, 3, 5)])


def quantize(positions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``[C, T, 22, 3]`` metres -> ``(uint16 [C, T, 22, 3], origin [3], scale [3])``; value = origin + q * scale."""
    lo = positions.reshape(-1, 3).min(axis=0)
    hi = positions.reshape(-1, 3).max(axis=0)
    scale = np.maximum(hi - lo, 1e-6) / 65535.0
    q = np.round((positions - lo) / scale)
    return np.clip(q, 0, 65535).astype("<u2"), lo, scale


def scene_page(positions: np.ndarray, partners: np.ndarray, frames_per_clip: int, fps: float = FPS,
               title: str = "mcia scene") -> str:
    """The HTML text for positions ``[C, T, 22, 3]`` (metres, y-up) and partners ``[clips, C]``."""
    positions = np.asarray(positions, np.float64)
    partners = np.asarray(partners)
    if positions.ndim != 4 or positions.shape[2:] != (NUM_JOINTS, 3) or min(positions.shape[:2]) < 1:
        raise ValueError(f"positions must be [characters, frames, {NUM_JOINTS}, 3], got {positions.shape}")
    if not np.isfinite(positions).all():
        raise ValueError("positions have non-finite values")
    C, T = positions.shape[:2]
    if partners.ndim != 2 or partners.shape[1] != C or partners.shape[0] < 1:
        raise ValueError(f"partners must be [clips, {C}], got {partners.shape}")
    if frames_per_clip < 1 or partners.shape[0] * frames_per_clip != T:
        raise ValueError(f"{partners.shape[0]} clips of {frames_per_clip} frames do not make {T} frames")
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    q, origin, scale = quantize(positions)
    pelvis0 = positions[:, 0, 0]
    centre = pelvis0.mean(axis=0)
    data = {
        "characters": C, "frames": T, "fps": float(fps), "frames_per_clip": int(frames_per_clip),
        "parents": [int(p) for p in SMPL_PARENTS], "partners": partners.astype(int).tolist(),
        "palette": pair_palette(C), "single_colour": SINGLE_COLOUR,
        "centre": centre.tolist(), "radius": float(np.linalg.norm(pelvis0 - centre, axis=-1).max()),
        "origin": origin.tolist(), "scale": scale.tolist(),
        "positions": base64.b64encode(q.tobytes()).decode("ascii"),
    }
    text = json.dumps(data, separators=(",", ":")).replace("<", "\\u003c")  # nothing can close the <script>
    page = TEMPLATE.read_text(encoding="utf-8")
    page = page.replace("<title>mcia scene</title>", f"<title>{_escape(title)}</title>", 1)
    page = page.replace("/*SCENE_DATA*/", text, 1)
    return page.replace("/*THREE_BUNDLE*/", THREE_BUNDLE.read_text(encoding="utf-8"), 1)


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def write_scene_html(path: str | os.PathLike, positions: np.ndarray, partners: np.ndarray, frames_per_clip: int,
                     fps: float = FPS, title: str = "mcia scene") -> None:
    """Write ``scene.html`` (see :func:`scene_page`)."""
    Path(path).write_text(scene_page(positions, partners, frames_per_clip, fps, title), encoding="utf-8")
