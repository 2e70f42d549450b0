"""Re-groupings of a four-character planning unit (docs/METHOD.md §4).

An action is a partition of the unit's four characters into blocks of one or two. There are
10: the 3 perfect matchings (actions 0-2, so restricting to matchings is ``actions < 3``),
the 6 partitions with one pair and two singles (3-8) and the one with four singles (9).
A single gets a *virtual partner*: generated like a character, never observed, never shown,
measured or used as a guidance target.

Tables (static numpy, usable as constants inside ``jit``):

- ``REGROUPINGS [10, 4, 2]``: the group slots of each action, ``(a, b)`` member indices in
  0..3, ``b = VIRTUAL`` for a single's virtual partner; unused slots are ``(UNUSED, UNUSED)``.
- ``SLOT_VALID [10, 4]``: which slots of an action hold a group.
- ``PARTNER [10, 4]``: each character's partner under the action, ``-1`` when single.
- ``BLOCKS [10, 2]``: the 6 pairs then the 4 singles (``(i, VIRTUAL)``);
  ``BLOCK_MEMBERSHIP [10 actions, 10 blocks]`` says which blocks make an action, so that an
  action's logit is the sum of its blocks' scores.
- ``PERMUTED_ACTION [24, 10]``: the action a permutation of the characters maps each action to
  (for equivariance tests and augmentation).

A planner may choose from a subset of the actions (``ACTION_SETS``, :func:`allowed_actions`):
all 10, the 3 matchings, or ``"partnered"``: the actions that give as many real characters a
real partner as the unit allows (a full unit's 3 matchings; a unit holding one real pair and
two fillers, the actions that keep that pair together), so that nobody dances alone beside a
virtual partner while a real one stands in the unit.
"""

from __future__ import annotations

import itertools

import numpy as np

NUM_CHARACTERS = 4  # a planning unit
NUM_ACTIONS = 10
NUM_MATCHINGS = 3
MAX_GROUPS = 4
NOVELTY_WINDOW = 3  # re-groupings a unit remembers: the novelty memory of r_div (eq. 15)
VIRTUAL = -1
UNUSED = -2


def _partitions() -> list[list[tuple[int, ...]]]:
    """All partitions of {0,1,2,3} into blocks of size 1 or 2, matchings first."""
    pairs = list(itertools.combinations(range(4), 2))
    matchings = []
    for p in pairs:
        if 0 in p:
            rest = tuple(sorted(set(range(4)) - set(p)))
            matchings.append([p, rest])
    one_pair = [[p] + [(c,) for c in range(4) if c not in p] for p in pairs]
    singles = [[(c,) for c in range(4)]]
    return matchings + one_pair + singles


PARTITIONS: tuple[tuple[tuple[int, ...], ...], ...] = tuple(tuple(p) for p in _partitions())
assert len(PARTITIONS) == NUM_ACTIONS


def _tables():
    groups = np.full((NUM_ACTIONS, MAX_GROUPS, 2), UNUSED, np.int32)
    valid = np.zeros((NUM_ACTIONS, MAX_GROUPS), bool)
    partner = np.full((NUM_ACTIONS, NUM_CHARACTERS), -1, np.int32)
    for a, part in enumerate(PARTITIONS):
        for s, block in enumerate(part):
            groups[a, s] = (block[0], block[1] if len(block) == 2 else VIRTUAL)
            valid[a, s] = True
            if len(block) == 2:
                partner[a, block[0]], partner[a, block[1]] = block[1], block[0]
    return groups, valid, partner


REGROUPINGS, SLOT_VALID, PARTNER = _tables()

BLOCKS = np.array(
    list(itertools.combinations(range(4), 2)) + [(c, VIRTUAL) for c in range(4)], np.int32
)
NUM_BLOCKS = len(BLOCKS)
PAIR_BLOCKS = BLOCKS[:6]  # [6, 2] the blocks of two (the rest are singles)


def _membership() -> np.ndarray:
    m = np.zeros((NUM_ACTIONS, NUM_BLOCKS), np.float32)
    index = {tuple(b): i for i, b in enumerate(BLOCKS.tolist())}
    for a, part in enumerate(PARTITIONS):
        for block in part:
            key = (block[0], block[1]) if len(block) == 2 else (block[0], VIRTUAL)
            m[a, index[key]] = 1.0
    return m


BLOCK_MEMBERSHIP = _membership()
PERMUTATIONS = np.array(list(itertools.permutations(range(4))), np.int32)  # [24, 4]


def action_of_partner(partner: np.ndarray) -> int:
    """The action whose partner table row equals ``partner [4]`` (raises if none)."""
    hits = np.nonzero((PARTNER == np.asarray(partner)[None]).all(axis=1))[0]
    if len(hits) != 1:
        raise ValueError(f"partner table {partner!r} is not a partition into blocks of one or two")
    return int(hits[0])


def _permuted_actions() -> np.ndarray:
    """Character permutation perm sends character c to perm[c]; action a to out[p, a]."""
    out = np.zeros((len(PERMUTATIONS), NUM_ACTIONS), np.int32)
    for p, perm in enumerate(PERMUTATIONS):
        for a in range(NUM_ACTIONS):
            new = np.full(4, -1, np.int32)
            for c in range(4):
                if PARTNER[a, c] >= 0:
                    new[perm[c]] = perm[PARTNER[a, c]]
            out[p, a] = action_of_partner(new)
    return out


PERMUTED_ACTION = _permuted_actions()


ACTION_SETS = ("all", "matchings", "partnered")  # what a planner chooses from (allowed_actions)


def allowed_actions(action_set: str, real=None):
    """Which of the 10 actions a planner with ``action_set`` may choose, for a unit whose members
    are real where ``real [4]`` is 1 (None: all four; fillers 0). -> float ``[10]``, 1 = allowed.

    ``"partnered"``: the actions with the largest number of pairs of two real members. Raises
    for an unknown set (a static argument: checked while tracing)."""
    import jax.numpy as jnp

    if action_set not in ACTION_SETS:
        raise ValueError(f"action set must be one of {ACTION_SETS}, got {action_set!r}")
    if action_set == "all":
        return jnp.ones(NUM_ACTIONS, jnp.float32)
    if action_set == "matchings":
        return (jnp.arange(NUM_ACTIONS) < NUM_MATCHINGS).astype(jnp.float32)
    real = jnp.ones(NUM_CHARACTERS) if real is None else jnp.asarray(real, jnp.float32)
    both = real[PAIR_BLOCKS[:, 0]] * real[PAIR_BLOCKS[:, 1]]  # [6] pairs of two real members
    real_pairs = jnp.asarray(BLOCK_MEMBERSHIP[:, : len(PAIR_BLOCKS)]) @ both  # [10]
    return (real_pairs >= jnp.max(real_pairs) - 0.5).astype(jnp.float32)


def transitions(previous: np.ndarray, current: np.ndarray) -> np.ndarray:
    """Number of characters whose partner changed between two actions. [...] x [...] -> [...]."""
    import jax.numpy as jnp

    return jnp.sum(jnp.asarray(PARTNER)[previous] != jnp.asarray(PARTNER)[current], axis=-1)


def _slot_tables() -> tuple[np.ndarray, np.ndarray]:
    slot = np.zeros((NUM_ACTIONS, NUM_CHARACTERS), np.int32)
    side = np.zeros((NUM_ACTIONS, NUM_CHARACTERS), np.int32)
    for a in range(NUM_ACTIONS):
        for s in range(MAX_GROUPS):
            if SLOT_VALID[a, s]:
                for k in range(2):
                    c = REGROUPINGS[a, s, k]
                    if c >= 0:
                        slot[a, c], side[a, c] = s, k
    return slot, side


# Where each character's motion comes from under an action: group slot and side (0 = A, 1 = B).
SLOT_OF, SIDE_OF = _slot_tables()
