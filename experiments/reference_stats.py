"""The data's reference statistics of a shipped model, written beside it (``reference.npz``).

    python -m experiments.reference_stats [--model mcia/assets/salsa/model.msgpack] [--frames 30]

Reads the model's held-out windows (its training data's test pairs, rebuilt from the BVH files
when the cache is stale) and writes the data's mean jerk, the FID reference Gaussians, the
capsule radii, the data's PFC / foot skating / partner contact and the FID floor next to the
model, so ``experiments.evaluate`` and ``experiments.applications`` run without the data.
With the data present those commands recompute the statistics and check them against the file.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Optional

from mcia.cli import parse_config, run_main
from mcia.data import cmu
from mcia.data.dataset import DatasetConfig, prepare
from mcia.diffusion import pretrained
from mcia.evaluation import reference as REF
from mcia.interaction.space import SpaceConfig


@dataclasses.dataclass(frozen=True)
class ReferenceConfig:
    model: str = str(pretrained.DEFAULT_MODEL_PATH)
    frames: int = SpaceConfig.new  # the generated frames of a clip: FID windows have this length
    data_dir: Optional[str] = None  # BVH folder; None = the model's training data
    cache_dir: str = "data"


def held_out_windows(model, data_dir: str | None, cache_dir: str):
    """The model's held-out windows ``([M, 2, W, 262], valid [M, W], bvh_dir)``; the training
    windows when it has no held-out pairs. None when the data folder is absent."""
    train_config = model.meta.get("train_config", {})
    bvh_dir = data_dir or train_config.get("bvh_dir") or str(cmu.DEFAULT_DUET_DIR)
    if not Path(bvh_dir).is_dir():
        return None
    dataset, _, _ = prepare(DatasetConfig(
        bvh_dir=bvh_dir, cache=cache_dir, window=int(train_config.get("window", 40)),
        stride=int(train_config.get("stride", 5)), classes=tuple(train_config.get("classes", DatasetConfig.classes)),
        test_trials=tuple(model.meta.get("data", {}).get("test_pairs", ()))))
    if len(dataset.test):
        return dataset.test, dataset.test_valid, bvh_dir
    return dataset.train, dataset.train_valid, bvh_dir


def reference_for(model_path: str | Path, frames: int, data_dir: str | None = None, cache_dir: str = "data",
                  model=None) -> tuple[dict, str]:
    """The reference statistics of a model: recomputed from its data when present (and checked
    against the shipped file when there is one), else the shipped file. -> (stats, where from)."""
    model = model if model is not None else pretrained.load_model(model_path)
    shipped = REF.reference_path(model_path)
    data = held_out_windows(model, data_dir, cache_dir)
    if data is None:
        ref = REF.load_reference(shipped)
        if int(ref["frames"]) != frames:
            raise ValueError(f"{shipped}: statistics of {int(ref['frames'])}-frame windows, the evaluation's clips "
                             f"have {frames}; without the data they cannot be recomputed")
        return ref, f"shipped `{shipped.name}` ({str(ref['source'])})"
    windows, valid, bvh_dir = data
    ref = REF.compute_reference(windows, valid, frames=frames, source=f"held-out windows of {bvh_dir}")
    if shipped.is_file():
        stored = REF.load_reference(shipped)
        if int(stored["frames"]) == frames:
            REF.check_reference(stored, ref, where=str(shipped))
            return ref, f"held-out windows of `{bvh_dir}` (equal to the shipped `{shipped.name}`)"
    return ref, f"held-out windows of `{bvh_dir}`"


def write_reference(model_path: str | Path, frames: int = SpaceConfig.new, data_dir: str | None = None,
                    cache_dir: str = "data") -> Path:
    """Compute a model's reference statistics from its data and write them beside it."""
    model = pretrained.load_model(model_path)
    data = held_out_windows(model, data_dir, cache_dir)
    if data is None:
        raise ValueError(f"{model_path}: its data ({model.meta.get('train_config', {}).get('bvh_dir')}) is not "
                         "present; pass --data-dir")
    windows, valid, bvh_dir = data
    ref = REF.compute_reference(windows, valid, frames=frames, source=f"held-out windows of {bvh_dir}")
    return REF.save_reference(REF.reference_path(model_path), ref)


def main(argv: list[str] | None = None) -> dict:
    config = parse_config(ReferenceConfig, argv, description=__doc__)
    path = write_reference(config.model, config.frames, config.data_dir, config.cache_dir)
    ref = REF.load_reference(path)
    summary = {"path": str(path), "bytes": path.stat().st_size, "windows": int(ref["windows"]),
               "frames": int(ref["frames"]), **{k: float(ref[k]) for k in REF.SCALARS}}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    run_main(main)
