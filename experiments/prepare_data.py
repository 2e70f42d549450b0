"""Build (or reuse) the windowed CMU duet dataset and print its summary as one JSON line.

    python -m experiments.prepare_data [--data DIR] [--cache DIR] [--window 40] [--stride 5]

``--data`` is the source (BVH pairs or the SBU layout; ``--bvh-dir`` is the same flag), ``--cache``
the dataset cache (``--out`` is the same flag here).
"""

from __future__ import annotations

import json
import time

from mcia.cli import parse_config, run_main
from mcia.data.dataset import DatasetConfig, prepare


def main(argv: list[str] | None = None) -> dict:
    config = parse_config(DatasetConfig, argv, description=__doc__, aliases={"out": "cache"})
    t0 = time.time()
    dataset, path, rebuilt = prepare(config)
    summary = {k: v for k, v in dataset.meta.items() if k != "source_sha256"}
    summary.update(cache=str(path), rebuilt=rebuilt, seconds=round(time.time() - t0, 2))
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    run_main(main)
