"""Train the two-character diffusion model on the CMU duets (or resume it).

    python -m experiments.train_diffusion [--out runs/diffusion] [--train-steps 20000] [--width 256] ...

Every setting of ``mcia.diffusion.train.TrainConfig`` — its dataset (``--data``, ``--cache``,
``--window``, ...) and network size (``--width``, ``--blocks``, ...) included — is a flag
(``--help``). ``--data`` may also be the SBU Kinect layout (research use only, cite Yun et al.
2012), e.g. the fighting model:

    python -m experiments.train_diffusion --data ../shared/data/sbu_interaction \
        --motion-type fighting --stride 1 --out runs/fighting
 Stop it at any time; run the same
command again and it continues from the last checkpoint (step count and curve continue).
"""

from __future__ import annotations

import json

from mcia.cli import parse_config, run_main
from mcia.data.dataset import prepare
from mcia.diffusion.train import TrainConfig, train


def main(argv: list[str] | None = None) -> dict:
    config = parse_config(TrainConfig, argv, description=__doc__)
    dataset, path, _ = prepare(config.data)
    print(f"dataset {path}: {dataset.meta['train_windows']} train / {dataset.meta['test_windows']} "
          f"held-out windows (held-out pairs {dataset.meta['test_pairs']})")
    record = train(
        config,
        dataset.train,
        dataset.test,
        dataset.stats,
        motion_types=(config.motion_type,),
        extra_meta={"data": dataset.meta},
        train_valid=dataset.train_valid,
        val_valid=dataset.test_valid,
        feature_valid=dataset.feature_valid,
    )
    print(json.dumps(record))
    return record


if __name__ == "__main__":
    run_main(main)
