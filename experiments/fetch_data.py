"""Fetch the source data from its public sources, every file checked against the package's SHA-256 registry.

    python -m experiments.fetch_data [--datasets cmu_duets cmu_interactions sbu_interaction] [--dest DIR] [--base-url URL]

Default destination: ``MCIA_DATA``, else ``../shared/data`` beside the checkout when it exists,
else ``~/.local/share/mcia`` (see ``mcia/data/fetch.py``). Files already there with the right
hash are kept; a download whose hash differs is not kept. ``--base-url`` (or ``MCIA_DATA_URL``)
fetches from a mirror serving ``<url>/<dataset>/<file>``. The SBU set is fetched only when named
(research use only). Prints one JSON line last; exits 1 when a file failed.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from typing import Literal

from tqdm import tqdm

from mcia.cli import parse_config, run_main
from mcia.data import fetch as F

Dataset = Literal["cmu_duets", "cmu_interactions", "sbu_interaction"]


@dataclasses.dataclass(frozen=True)
class FetchConfig:
    datasets: tuple[Dataset, ...] = F.DEFAULT_DATASETS  # which datasets; sbu_interaction only when named
    dest: str = ""  # data folder (empty: MCIA_DATA, ../shared/data beside the checkout, or ~/.local/share/mcia)
    base_url: str = ""  # a mirror serving <url>/<dataset>/<file> (empty: MCIA_DATA_URL or the pinned sources)


def main(argv: list[str] | None = None) -> dict:
    config = parse_config(FetchConfig, argv, description=__doc__)
    entries = F.select(F.read_registry(), tuple(config.datasets))
    for name in config.datasets:
        print(f"{name}: {F.TERMS[name]}", file=sys.stderr)
    bar = tqdm(total=len(entries), unit="file", desc="fetch", file=sys.stderr)

    def progress(entry, ok):
        bar.set_postfix_str(entry.path if ok else f"FAILED {entry.path}")
        bar.update(1)

    summary = F.fetch(tuple(config.datasets), config.dest or None, config.base_url or None, progress, entries)
    bar.close()
    for message in summary["failed"]:
        print(f"error: {message}", file=sys.stderr)
    print(json.dumps(summary | {"failed": len(summary["failed"])}))
    if summary["failed"]:
        raise SystemExit(1)
    return summary


if __name__ == "__main__":
    run_main(main)
