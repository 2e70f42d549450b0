"""The transition planner's network (docs/METHOD.md §6): a permutation-aware policy over re-groupings.

Each character's observation (in its own frame) is encoded by one shared MLP; each possible
*block* (the 6 pairs and the 4 singles) gets a score from its members' encodings (symmetric in
the two members), their relative geometry (distance, facings, where each stands in the other's
frame: nothing depends on the unit's heading), whether they dance together now and whether they
were grouped together within the novelty window; a re-grouping's logit is the sum
of its blocks' scores plus a learned multiple of how often it was used in the novelty window;
the re-groupings outside the unit's allowed set (``Observation.allowed``) get probability 0.
Permuting the characters therefore permutes the action probabilities the same way. The value
head reads permutation-invariant pooled encodings.
"""

from __future__ import annotations

import dataclasses

import chex
import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from mcia.interaction import groups as G
from mcia.interaction import env as E
from mcia.interaction.env import Observation

_PAIRS = np.asarray(G.PAIR_BLOCKS)  # [6, 2]; NumPy: no backend at import (jax.distributed starts first)
DISALLOWED = -1e9  # the logit of an action outside the unit's allowed set


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
    hidden: int = 64
    layers: int = 2


def _mlp(x, hidden: int, layers: int, out: int, name: str, final_scale: float = 1.0):
    for i in range(layers):
        x = nn.tanh(nn.Dense(hidden, name=f"{name}_{i}")(x))
    return nn.Dense(out, kernel_init=nn.initializers.orthogonal(final_scale), name=f"{name}_out")(x)


class Planner(nn.Module):
    """``obs -> (distrax.Categorical over the 10 re-groupings, value)`` for one unit; ``vmap``
    (or leading batch dims through ``jax.vmap``) for many."""

    config: PlannerConfig = PlannerConfig()

    @nn.compact
    def __call__(self, obs: Observation):
        chex.assert_rank([obs.pelvis, obs.facing, obs.velocity, obs.poses], 2)
        c = self.config
        # Pelvis positions/velocities are metres and m/s; poses are metres: one scale is fine.
        h = obs.characters  # [4, D]
        for i in range(c.layers):
            h = nn.tanh(nn.Dense(c.hidden, name=f"character_{i}")(h))  # [4, H]
        context = jnp.mean(h, axis=0)  # permutation invariant

        a, b = _PAIRS[:, 0], _PAIRS[:, 1]
        dist = jnp.linalg.norm(obs.pelvis[a] - obs.pelvis[b], axis=-1, keepdims=True)
        facing_dot = jnp.sum(obs.facing[a] * obs.facing[b], axis=-1, keepdims=True)
        # Where each stands in the other's frame, symmetric in the two (heading free).
        b_from_a = E.in_own_frame(obs.pelvis[b] - obs.pelvis[a], obs.facing[a])
        a_from_b = E.in_own_frame(obs.pelvis[a] - obs.pelvis[b], obs.facing[b])
        together = obs.partner[a, b][:, None]
        met = 0.5 * (obs.met[a, b] + obs.met[b, a])[:, None]  # grouped together within the novelty window
        pair_in = jnp.concatenate([h[a] + h[b], h[a] * h[b], dist, facing_dot, b_from_a + a_from_b,
                                   b_from_a * a_from_b, together, met, jnp.broadcast_to(context, (6, c.hidden))],
                                  axis=-1)
        pair_scores = _mlp(pair_in, c.hidden, 1, 1, "pair", 0.01)[:, 0]  # [6]
        single = (1.0 - obs.partner.sum(axis=1))[:, None]  # 1 when dancing alone now
        single_in = jnp.concatenate([h, single, jnp.broadcast_to(context, (4, c.hidden))], axis=-1)
        single_scores = _mlp(single_in, c.hidden, 1, 1, "single", 0.01)[:, 0]  # [4]
        blocks = jnp.concatenate([pair_scores, single_scores])  # BLOCKS order
        recent_weight = self.param("recent_weight", nn.initializers.zeros, ())
        logits = jnp.asarray(G.BLOCK_MEMBERSHIP) @ blocks + recent_weight * obs.recent
        logits = jnp.where(obs.allowed > 0, logits, DISALLOWED)  # finite: 0 * log p stays 0 in the entropy

        pooled = jnp.concatenate([context, jnp.max(h, axis=0), jnp.sort(obs.recent)[::-1],
                                  obs.progress[None], jnp.sum(obs.partner)[None] / 4.0])
        value = _mlp(pooled, c.hidden, c.layers, 1, "value", 1.0)[0]
        return distrax.Categorical(logits=logits), value


def permute_observation(obs: Observation, perm: jax.Array, perm_index: int) -> Observation:
    """The observation with the characters relabelled: new character ``perm[c]`` is old ``c``.
    ``perm_index`` is its row in ``groups.PERMUTATIONS`` (for mapping the action counts)."""
    inv = jnp.argsort(perm)
    mapped = jnp.asarray(G.PERMUTED_ACTION)[perm_index]  # old action -> new action
    return obs._replace(pelvis=obs.pelvis[inv], facing=obs.facing[inv], velocity=obs.velocity[inv],
                        poses=obs.poses[inv], partner=obs.partner[inv][:, inv], met=obs.met[inv][:, inv],
                        recent=jnp.zeros_like(obs.recent).at[mapped].set(obs.recent),
                        allowed=jnp.zeros_like(obs.allowed).at[mapped].set(obs.allowed))
