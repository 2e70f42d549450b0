"""The data's reference statistics of a shipped model, written beside it (``reference.npz``).

    python -m experiments.reference_stats [--model mcia/assets/fighting/model.msgpack]

Reads the model's held-out windows (its training data's test pairs, rebuilt from the source
files when the cache is stale) and writes the data's mean jerk, the FID reference Gaussians, the
capsule radii, the data's PFC / foot skating / partner contact and the FID floor next to the
model, so ``experiments.evaluate`` and ``experiments.applications`` run without the data.
With the data present those commands recompute the statistics and check them against the file.
"""

from __future__ import annotations

import dataclasses
import json

from mcia.cli import parse_config, run_main
from mcia.data.dataset import cache_field
from mcia.diffusion import pretrained
from mcia.evaluation import reference as REF
from mcia.interaction import env as E
from mcia.interaction.space import SpaceConfig


@dataclasses.dataclass(frozen=True)
class ReferenceConfig:
    model: str = str(pretrained.DEFAULT_MODEL_PATH)  # the shipped model the statistics go beside
    space: SpaceConfig = E.PLANNING_SPACE  # the space whose clips the tables measure (FID windows: its new frames)
    # Source data; "" = the model's training data
    data: str = ""
    cache: str = cache_field()  # dataset cache directory


def main(argv: list[str] | None = None) -> dict:
    config = parse_config(ReferenceConfig, argv, description=__doc__)
    path = REF.write_reference(config.model, pretrained.load_model(config.model), config.space.new, config.data,
                               config.cache)
    ref = REF.load_reference(path)
    summary = {"path": str(path), "bytes": path.stat().st_size, "windows": int(ref["windows"]),
               "frames": int(ref["frames"]), **{k: float(ref[k]) for k in REF.SCALARS}}
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    run_main(main)
