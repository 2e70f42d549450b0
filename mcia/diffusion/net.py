"""What generation needs of a trained two-character model, as one pytree.

A :class:`Net` carries the parameters, the normalisation statistics, the motion type and the
noise schedule as arrays (arguments of compiled functions, not constants), and the network's
``apply`` as a static field — as flax's ``TrainState`` keeps ``apply_fn`` — so that a function
of ``net`` needs nothing else of the model, and ``jit`` caches its programs per network kind.
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
from flax import struct

from mcia import representation as rep
from mcia.diffusion.schedule import Schedule, cosine_schedule

# apply(params, x [B, 2, F, 262], t [B] int, motion_type [B] int) -> x0 [B, 2, F, 262]
ApplyFn = Callable[[Any, jax.Array, jax.Array, jax.Array], jax.Array]


@struct.dataclass
class Net:
    """A two-character denoiser ready to sample: ``net.denoise(x, t, c) -> x0``."""

    params: Any
    stats: rep.NormStats
    motion_type: jax.Array  # int scalar: the motion type generated
    null_type: jax.Array  # int scalar: the classifier-free-guidance null type
    schedule: Schedule
    apply: ApplyFn = struct.field(pytree_node=False)

    def denoise(self, x: jax.Array, t: jax.Array, motion_type: jax.Array) -> jax.Array:
        """``x [B, 2, F, 262]``, ``t [B]``, ``motion_type [B]`` -> x0 ``[B, 2, F, 262]``."""
        return self.apply(self.params, x, t, motion_type)


def make_net(apply: ApplyFn, params, stats: rep.NormStats, motion_type: int = 0, null_type: int = 1,
             schedule: Schedule | None = None) -> Net:
    """A :class:`Net` from its parts (arrays converted; the cosine schedule by default).

    ``apply`` must be hashable and stable (a module-level function or a
    :class:`~mcia.diffusion.denoiser.DenoiserApply`): it is part of every compiled program's key.
    """
    return Net(params, rep.NormStats(jnp.asarray(stats.mean), jnp.asarray(stats.std)),
               jnp.asarray(motion_type, jnp.int32), jnp.asarray(null_type, jnp.int32),
               cosine_schedule() if schedule is None else schedule, apply)
