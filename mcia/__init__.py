"""mcia: large-scale multi-character interaction synthesis in pure JAX.

Layout follows the method (docs/METHOD.md): ``mcia.data`` (BVH, loaders, dataset) ->
``mcia.representation`` (InterGen's 262 features a frame) -> ``mcia.diffusion``
(two-character model, sampler, training) -> interaction space and environment ->
planner and PPO -> evaluation. Nothing imports "upwards".
"""

import os as _os
from importlib import metadata as _metadata

__version__ = "0.1.0"

# XLA:CPU in jaxlib 0.10 hands some reductions to YNNPACK ("YNN fusions"). On an AMD EPYC with
# AVX2 (no AVX-512; the machines before it ran the same programs) one of those fusions segfaults
# inside YNNPACK's transpose (``slinky::fuse_contiguous_dims``) when the Jacobi order's guidance
# is vmapped over 4 or more units. Leaving the reductions to XLA's own code avoids it; dots
# and element-wise fusions keep their default. XLA reads XLA_FLAGS once, when the first
# computation starts the backend, so the flag is added here, before anything of mcia runs. A user's own
# ``--xla_cpu_experimental_ynn_fusion_type`` is left as given; other jaxlib versions (where the
# flag may not exist, and an unknown flag stops XLA) are left alone. docs/DECISIONS.md.
YNN_WORKAROUND_FLAG = "--xla_cpu_experimental_ynn_fusion_type=-reduce"


def _jaxlib_version() -> str:
    try:
        return _metadata.version("jaxlib")
    except _metadata.PackageNotFoundError:
        return ""


def xla_flags_with_workaround(flags: str, jaxlib_version: str) -> str:
    """``XLA_FLAGS`` with :data:`YNN_WORKAROUND_FLAG` added for jaxlib 0.10.x, unless the user
    already chose the YNN fusion types (then ``flags`` unchanged)."""
    if not jaxlib_version.startswith("0.10.") or "xla_cpu_experimental_ynn_fusion_type" in flags:
        return flags
    return f"{flags} {YNN_WORKAROUND_FLAG}".strip()


_flags = _os.environ.get("XLA_FLAGS", "")
_with_workaround = xla_flags_with_workaround(_flags, _jaxlib_version())
if _with_workaround != _flags:  # no empty XLA_FLAGS where there was none
    _os.environ["XLA_FLAGS"] = _with_workaround
