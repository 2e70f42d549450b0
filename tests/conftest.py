"""Suite-wide settings.

The suite is compile-bound (XLA compiling one program after another on one thread), so it runs
with XLA's optimisation passes off (``JAX_DISABLE_MOST_OPTIMIZATIONS=1``): the same programs,
compiled faster and run slower. Measured on two cores: tests/test_interaction.py 256 s -> 182 s,
all passing (docs/DECISIONS.md). Set ``JAX_DISABLE_MOST_OPTIMIZATIONS=0`` to test the programs as
the commands compile them. Set here, before anything compiles, and in the environment, so that
the commands the tests start as subprocesses get it too (the multi-host workers, the
forced-device run of test_sharding). The one place this is set for the tests.
"""

from __future__ import annotations

import os

os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")

import jax  # noqa: E402

jax.config.update("jax_disable_most_optimizations", os.environ["JAX_DISABLE_MOST_OPTIMIZATIONS"] not in ("0", ""))
