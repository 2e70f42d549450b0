"""Look at a real pair: an animation, a key-frame figure and one 22-joint BVH per dancer.

    python -m experiments.preview [--bvh-dir DIR] --pair NN [--start S] --seconds S --out DIR

Writes ``pair_NN.gif`` (``.mp4`` with ``--video mp4`` where ffmpeg exists), ``pair_NN_keyframes.png``
(earlier frames less saturated) and ``pair_NN_<person>.bvh`` (the SMPL 22-joint skeleton,
opens in Blender), then prints one JSON line with the files written.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Literal
from pathlib import Path

import numpy as np

from mcia import viz
from mcia.cli import parse_config, run_main
from mcia.data import cmu
from mcia.data.dataset import source_field
from mcia.data.export import write_smpl_bvh
from mcia.data.skeleton import FPS


@dataclasses.dataclass(frozen=True)
class PreviewConfig:
    bvh_dir: str = source_field()  # source data: a directory of BVH pairs
    pair: str = "01"  # trial number of the pair
    start: float = 0.0  # seconds into the trial
    seconds: float = 8.0  # length of the excerpt
    out: str = "out/preview"  # output directory
    video: Literal["gif", "mp4"] = "gif"  # animation format
    keyframes: int = 6  # poses in the key-frame figure


def main(argv: list[str] | None = None) -> dict:
    config = parse_config(PreviewConfig, argv, description=__doc__)
    if config.seconds <= 0:
        raise ValueError(f"--seconds must be positive, got {config.seconds}")
    if config.video not in ("gif", "mp4"):
        raise ValueError(f"--video must be gif or mp4, got {config.video!r}")
    (motion,) = cmu.load_duets(config.bvh_dir, trials=[config.pair])
    total = motion.positions.shape[1]
    first = int(round(config.start * FPS))
    if first >= total:
        raise ValueError(f"--start {config.start} s is past the end of pair {config.pair} ({total / FPS:.1f} s)")
    last = min(total, first + int(round(config.seconds * FPS)))
    positions = motion.positions[:, first:last]  # [2, F, 22, 3]
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = f"pair_{config.pair}"
    video = viz.animate(positions, out / f"{stem}.{config.video}", fps=FPS, title=motion.name)
    frames = np.linspace(0, positions.shape[1] - 1, config.keyframes).round().astype(int).tolist()
    keys = viz.keyframe_figure(positions, out / f"{stem}_keyframes.png", frames, title=motion.name)
    bvhs = []
    for person, path in enumerate(motion.files):
        target = out / f"{stem}_{Path(path).stem}.bvh"
        write_smpl_bvh(target, positions[person], fps=FPS)
        bvhs.append(str(target))
    summary = {"pair": motion.name, "frames": int(positions.shape[1]), "fps": FPS,
               "animation": str(video), "keyframes": str(keys), "bvh": bvhs}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    run_main(main)
