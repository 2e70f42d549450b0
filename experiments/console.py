"""Console scripts: ``mcia <verb> [flags]`` and one ``mcia-<verb>`` per entry point (``pyproject.toml``).

Each runs the ``experiments.<module>`` of the same name with the same flags, through
``mcia.cli.run_main`` (expected errors: one line, non-zero exit).
"""

from __future__ import annotations

import importlib
import sys

# verb -> module under experiments/
VERBS = {
    "fetch-data": "fetch_data",
    "prepare-data": "prepare_data",
    "preview": "preview",
    "train-diffusion": "train_diffusion",
    "ship-model": "ship_model",
    "sample-quality": "sample_quality",
    "generate": "generate",
    "ppo": "ppo",
    "evaluate": "evaluate",
    "applications": "applications",
}


def run(verb: str, argv: list[str]) -> None:
    from mcia.cli import run_main

    module = importlib.import_module(f"experiments.{VERBS[verb]}")  # imported late: `mcia --help` stays fast
    sys.argv = [f"mcia {verb}", *argv]
    run_main(module.main)


def main() -> None:
    """``mcia <verb> [flags]``."""
    args = sys.argv[1:]
    if not args or args[0] in ("-h", "--help"):
        print("usage: mcia <verb> [flags]   (mcia <verb> --help for its flags)\n\nverbs:\n  "
              + "\n  ".join(f"{v:<16} python -m experiments.{m}" for v, m in VERBS.items()))
        sys.exit(0 if args else 2)
    if args[0] not in VERBS:
        print(f"error: unknown verb {args[0]!r}; choose from {', '.join(VERBS)}", file=sys.stderr)
        sys.exit(2)
    run(args[0], args[1:])


def _script(verb: str):
    def entry() -> None:
        run(verb, sys.argv[1:])

    entry.__name__ = entry.__qualname__ = verb.replace("-", "_")
    entry.__doc__ = f"``mcia-{verb}``: ``python -m experiments.{VERBS[verb]}``."
    return entry


fetch_data = _script("fetch-data")
prepare_data = _script("prepare-data")
preview = _script("preview")
train_diffusion = _script("train-diffusion")
ship_model = _script("ship-model")
sample_quality = _script("sample-quality")
generate = _script("generate")
ppo = _script("ppo")
evaluate = _script("evaluate")
applications = _script("applications")
