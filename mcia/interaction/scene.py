"""Scenes of any size (docs/METHOD.md §5 "Scenes", "Large scenes", "Adding characters").

A scene holds a fixed capacity of character slots (a multiple of four), so that adding
characters never changes a shape and never recompiles: a slot is *real* when it holds a
character of the scene; empty slots and the fillers of the last unit are *imaginary* (generated
unobserved, never shown, measured or used as a guidance target). A character keeps its slot for
the whole scene. Characters are grouped into four-character planning units by the paper's
greedy distance-based strategy (:func:`form_units`: current pairs are never split), at the start
from the pairs' grid placements and again inside :func:`rollout` every ``reform_every`` clips as
the crowd moves; units are independent given the scene, so a scene clip is a ``vmap`` over
units, and each unit keeps a distance from the other units' characters through their previous
clip. The novelty memory is per character (whom it was grouped with in its last clips), so it
survives re-forming; :func:`unit_recent` reads it as each unit's recent re-groupings.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import chex
import jax
import jax.numpy as jnp
import numpy as np

from mcia import representation as rep
from mcia import sharding
from mcia.interaction import groups as G
from mcia.diffusion.net import Net
from mcia.interaction.guidance import Targets, hips_xz
from mcia.interaction.space import SpaceConfig, units_clip


class Scene(NamedTuple):
    """A running scene (a pytree).

    window: ``[C, W, 262]`` each slot's last window, world features (its last H frames are what
    the next clip observes); real: ``[C]`` 1 for characters of the scene; observed: ``[C]`` 1
    once a character has a history (0 before its first clip); units: ``[U, 4]`` slot indices of
    each planning unit (C = 4U); partner: ``[C]`` each slot's current partner slot, -1 single;
    memory: ``[C, K]`` the slot each character was grouped with in its last K clips, newest first
    (a filler counts, -1 a virtual partner, ``NO_MEMORY`` before its first; what a planner's
    novelty feature reads through :func:`unit_recent`); clip: ``[]`` clips generated after the
    first (a planner's episode progress).
    """

    window: jax.Array
    real: jax.Array
    observed: jax.Array
    units: jax.Array
    partner: jax.Array
    memory: jax.Array
    clip: jax.Array


PAIR_SPACING = 2.5  # metres between neighbouring pairs when a scene starts on its grid
NO_MEMORY = -2  # a memory entry from before the character's first clip
# Re-form the units before every clip: the most partners met of 0, 1, 2, 4 (docs/DECISIONS.md "Planning units").
REFORM_EVERY = 1
# When re-forming, dancers who met in their memory count as this many metres farther apart
# (form_units). 0: distance alone, the paper's strategy, under which a swap's new couples, both at
# their unit's centre, re-form the same unit for ever (every dancer meets the same three others).
# 3 m mixes the crowd; with a planner trained in that world the TS claim and the 64-character
# partner count hold, at a measured cost in contact and FID_i (docs/DECISIONS.md, "Units that mix").
MET_PENALTY_M = 3.0
# A unit whose real dancers stand farther apart than this (metres, pelvises at the last frame)
# keeps its grouping: a swap there sends the new couples running metres in one clip. The greedy
# forming joins whatever pairs are left, up to 15 m apart in a 64-character crowd, and a random
# re-grouping swaps them (docs/DECISIONS.md, "A reach limit"). 0: no limit (the paper's).
REACH_M = 4.0


def check_metres(value: float, name: str, zero: str = "") -> None:
    """ValueError naming ``name`` (the flag or field) unless ``value`` is in metres >= 0 (a
    ``MET_PENALTY_M`` or ``REACH_M``); ``zero`` says what 0 means, e.g. " (0: no limit)"."""
    if not value >= 0.0:
        raise ValueError(f"{name} must be >= 0 metres{zero}, got {value}")


def fresh_memory(partner: jax.Array, window: int = G.NOVELTY_WINDOW) -> jax.Array:
    """``[C, K]`` holding only each character's current partner. partner ``[C]``."""
    partner = jnp.asarray(partner, jnp.int32)
    return jnp.full((partner.shape[0], window), NO_MEMORY, jnp.int32).at[:, 0].set(partner)


def capacity_for(characters: int) -> int:
    """Slots for ``characters``: the next multiple of four."""
    return 4 * max(1, math.ceil(characters / 4))


def form_units(hips: jax.Array, real: jax.Array, partner: jax.Array, met: jax.Array | None = None,
               met_penalty_m: float = 0.0) -> jax.Array:
    """The greedy distance-based units, traceable (``jit``/``scan``, fixed shapes).

    The atoms are the current groups: a real character and its real partner (never split), or a
    real single. Repeatedly the first unplaced atom (lowest slot) opens a unit, which is filled
    to four characters with the unplaced atoms (that still fit) nearest to its centre; imaginary
    slots fill what is left, in slot order, so they end up in the last units. Within a unit the
    order is the order of placement (a pair's lower slot first).

    hips ``[C, 2]`` horizontal pelvis positions; real ``[C]``; partner ``[C]`` (-1 single).
    met ``[C, C]`` (optional): 1 where two characters were grouped together lately; an atom one of
    whose characters met one of the opening atom's counts as ``met_penalty_m`` metres farther
    away (squared distances add), so a crowd whose units would re-form as before mixes instead
    (0, the default: distance alone, the paper's strategy).
    -> units ``[C / 4, 4]`` slot indices, every slot exactly once.
    """
    c = hips.shape[0]
    if c % 4:
        raise ValueError(f"form_units: slot count {c} is not a multiple of 4")
    chex.assert_shape((real, partner), (c,))
    real = jnp.asarray(real) > 0
    partner = jnp.asarray(partner, jnp.int32)
    slot = jnp.arange(c)
    mate_ok = (partner >= 0) & real & real[jnp.maximum(partner, 0)]
    mate = jnp.where(mate_ok, partner, -1)
    leader = real & ((mate < 0) | (slot < mate))  # one slot names each atom
    size = 1 + (mate >= 0)
    centre = jnp.where((mate >= 0)[:, None], 0.5 * (hips + hips[jnp.maximum(mate, 0)]), hips)
    penalty = None  # [C, C] squared metres added to atom j's distance from opener i
    if met is not None and met_penalty_m > 0.0:
        chex.assert_shape(met, (c, c))

        def with_mate(m):  # row i also holds its mate's row: the atom's characters
            return m | ((mate >= 0)[:, None] & m[jnp.maximum(mate, 0)])

        atom_met = with_mate(with_mate(jnp.asarray(met) > 0).T).T  # an atom's characters met the other's
        penalty = met_penalty_m ** 2 * atom_met.astype(jnp.float32)
    pos = jnp.arange(4)

    def put(row, count, atom, ok):
        """Write ``atom`` (and its mate) at positions ``count``, ``count + 1`` of ``row [4]``."""
        row = jnp.where(ok & (pos == count), atom, row)
        return jnp.where(ok & (mate[atom] >= 0) & (pos == count + 1), mate[atom], row)

    def one_unit(u, carry):
        placed, units = carry
        open_ = leader & ~placed
        ok = open_.any()
        first = jnp.argmax(open_)
        row = put(jnp.full((4,), -1, jnp.int32), 0, first, ok)
        count = jnp.where(ok, size[first], 0)
        placed = placed.at[first].set(placed[first] | ok)
        distance = jnp.sum((centre - centre[first]) ** 2, axis=-1)
        if penalty is not None:
            distance = distance + penalty[first]
        for _ in range(3):  # at most three more atoms fill a unit
            fits = leader & ~placed & (size <= 4 - count) & ok
            near = jnp.argmin(jnp.where(fits, distance, jnp.inf))  # ties: the lowest slot
            take = fits.any()
            row = put(row, count, near, take)
            count = count + jnp.where(take, size[near], 0)
            placed = placed.at[near].set(placed[near] | take)
        return placed, units.at[u].set(row)

    u = c // 4
    _, units = jax.lax.fori_loop(0, u, one_unit, (jnp.zeros(c, bool), jnp.full((u, 4), -1, jnp.int32)))
    # Imaginary slots fill the gaps in order (the greedy leaves exactly as many gaps as fillers).
    flat = units.reshape(-1)
    gap = flat < 0
    fillers = jnp.argsort(real, stable=True)  # imaginary slots first, in slot order
    flat = jnp.where(gap, fillers[jnp.maximum(jnp.cumsum(gap) - 1, 0)], flat)
    return flat.reshape(u, 4).astype(jnp.int32)


def met_matrix(members: jax.Array, memory: jax.Array) -> jax.Array:
    """``[M, M]`` 1 where member j is among the characters member i was grouped with in its
    memory (one of its last K clips, the current one included). members ``[M]`` identities
    (scene slots; a unit's 4 or the whole scene's ``arange(C)``), memory ``[M, K]`` identities."""
    return (memory[:, None, :] == members[None, :, None]).any(axis=-1).astype(jnp.float32)


def scene_units(scene: Scene, met_penalty_m: float = MET_PENALTY_M) -> jax.Array:
    """The units :func:`form_units` makes of a running scene: its pairs at the last frame of
    each character's window (``met_penalty_m``: characters who met in their memory count as that
    much farther apart). -> ``[U, 4]``."""
    met = met_matrix(jnp.arange(scene.memory.shape[0]), scene.memory) if met_penalty_m else None
    return form_units(hips_xz(scene.window[:, -1:])[:, 0], scene.real, scene.partner, met, met_penalty_m)


def reform_units(scene: Scene, reform_every: int = REFORM_EVERY, met_penalty_m: float = MET_PENALTY_M) -> Scene:
    """The scene with its units re-formed (:func:`scene_units`) when its next clip's index
    (``scene.clip``) is a multiple of ``reform_every`` (static; 0: never), else unchanged."""
    if reform_every <= 0:
        return scene
    due = scene.clip % reform_every == 0
    return scene._replace(units=jnp.where(due, scene_units(scene, met_penalty_m), scene.units))


def unit_recent(scene: Scene) -> jax.Array:
    """Each unit's last K re-groupings, newest first, as action indices in the unit's current
    slot order, read from the characters' memory; a partner outside the unit counts as none;
    -1 where a member has no memory yet. -> ``[U, K]``."""
    mem = scene.memory[scene.units]  # [U, 4, K] global slots
    match = jax.vmap(lambda m: grouping_match(m, scene.units), in_axes=2, out_axes=1)(mem)  # [U, K, 10]
    mem = jnp.swapaxes(mem, 1, 2)  # [U, K, 4]
    undefined = (mem == NO_MEMORY).any(axis=-1) | ~match.any(axis=-1)
    return jnp.where(undefined, -1, jnp.argmax(match, axis=-1)).astype(jnp.int32)


def grouping_match(mates: jax.Array, units: jax.Array) -> jax.Array:
    """Which re-grouping each unit's members' mates make: mates ``[U, 4]`` the global slot each
    member is grouped with (anything outside the unit: none), units ``[U, 4]``. -> ``[U, 10]``
    bool, at most one True per unit."""
    local = jnp.full(units.shape, -1, jnp.int32)
    for k in range(4):
        local = jnp.where(mates == units[:, k : k + 1], k, local)
    return (local[:, None, :] == jnp.asarray(G.PARTNER)[None]).all(axis=-1)


def unit_actions(partner: jax.Array, units: jax.Array) -> jax.Array:
    """Each unit's current re-grouping from the scene's partner table. partner ``[C]``,
    units ``[U, 4]`` -> ``[U]`` action indices; a partner outside the unit counts as none."""
    return jnp.argmax(grouping_match(partner[units], units), axis=-1).astype(jnp.int32)


def unit_spread(scene: Scene) -> jax.Array:
    """Each unit's largest horizontal distance (m) between two of its real characters' pelvises at
    the last frame of their windows (0 for a unit with one real character). -> ``[U]``."""
    hips = hips_xz(scene.window[:, -1:])[:, 0][scene.units]  # [U, 4, 2]
    real = (scene.real > 0)[scene.units]  # [U, 4]
    d = jnp.linalg.norm(hips[:, :, None] - hips[:, None], axis=-1)
    return jnp.where(real[:, :, None] & real[:, None], d, 0.0).max(axis=(1, 2))


def out_of_reach(scene: Scene, reach_m: float = REACH_M) -> jax.Array:
    """``[U]`` bool: units whose real dancers stand farther apart than ``reach_m`` (static; 0: no
    limit, every unit within reach), which keep their grouping (:func:`within_reach`)."""
    if reach_m <= 0.0:
        return jnp.zeros(scene.units.shape[0], bool)
    return unit_spread(scene) > reach_m


def within_reach(scene: Scene, actions: jax.Array, reach_m: float = REACH_M) -> jax.Array:
    """``actions [U]`` with every unit out of reach (:func:`out_of_reach`) keeping its current
    grouping instead. -> ``[U]``."""
    current = unit_actions(scene.partner, scene.units)
    return jnp.where(out_of_reach(scene, reach_m), current, jnp.asarray(actions, jnp.int32))


def apply_actions(partner: jax.Array, units: jax.Array, actions: jax.Array) -> jax.Array:
    """The scene's partner table after each unit took its re-grouping. -> ``[C]``."""
    local = jnp.asarray(G.PARTNER)[actions]  # [U, 4] local partner index or -1
    glob = jnp.where(local >= 0, jnp.take_along_axis(units, jnp.maximum(local, 0), axis=1), -1)
    return partner.at[units.reshape(-1)].set(glob.reshape(-1))


def external_targets(window: jax.Array, real: jax.Array, units: jax.Array, config: SpaceConfig) -> Targets:
    """Per unit, the other units' characters as guidance targets over the next window.

    Their positions over the next window are not known yet: the observed frames use their last
    H frames (the same moments), the generated frames hold their last position. -> hips
    ``[U, C, W, 2]``, valid ``[U, C]``.
    """
    h = config.observed
    hips = hips_xz(window[:, -h:])  # [C, H, 2]
    hold = jnp.repeat(hips[:, -1:], config.new, axis=1)
    track = jnp.concatenate([hips, hold], axis=1)  # [C, W, 2]
    in_unit = (jnp.arange(window.shape[0])[None, :, None] == units[:, None, :]).any(axis=-1)  # [U, C]
    valid = real[None, :] * (1.0 - in_unit)
    return Targets(jnp.broadcast_to(track, (units.shape[0],) + track.shape), valid)


def scene_clip(net: Net, key: jax.Array, scene: Scene, actions: jax.Array, config: SpaceConfig,
               frames: rep.CanonicalFrame | None = None, mesh=None) -> tuple[Scene, jax.Array, jax.Array]:
    """The next clip of every unit (:func:`~mcia.interaction.space.units_clip`) under ``actions [U]``.

    frames: optional per-unit, per-slot canonical frames ``[U, 4]`` (placing a first clip).
    mesh: optional ``jax.sharding.Mesh`` (``mcia.sharding.make_mesh``) over which the units are
    split (the per-unit inputs and windows); a unit count that is not a multiple of its device
    count runs replicated instead (``sharding.constrain_batch``). Same result either way.
    -> (scene with the new windows and partners, new frames ``[C, w, 262]`` world features, the
    same before seam blending).
    """
    u = scene.units.shape[0]
    chex.assert_shape(actions, (u,))
    # A slot still holding the empty scene's zero window was neither generated nor placed.
    placed = jnp.any(scene.window[:, -config.observed:] != 0, axis=(1, 2)).astype(jnp.float32)
    external = external_targets(scene.window, scene.real * placed, scene.units, config)
    history = scene.window[:, -config.observed:][scene.units]  # [U, 4, H, 262]
    keys = jax.random.split(key, u)
    per_unit = (keys, history, scene.real[scene.units], scene.observed[scene.units], actions, external.hips,
                external.valid)
    per_unit = sharding.constrain_batch(per_unit if frames is None else per_unit + (frames,), mesh)

    k, hist, real, obs, action, ext_hips, ext_valid = per_unit[:7]
    clip = units_clip(net, k, hist, real, action, Targets(ext_hips, ext_valid), config,
                      frames=None if frames is None else per_unit[7], observe=obs, mesh=mesh)
    windows, raw = clip.windows, clip.raw_windows
    windows, raw = sharding.constrain_batch((windows, raw), mesh)  # [U, 4, W, 262] each
    slots = scene.units.reshape(-1)
    new_window = scene.window.at[slots].set(windows.reshape((-1,) + windows.shape[2:]))
    raw_window = jnp.zeros_like(scene.window).at[slots].set(raw.reshape((-1,) + raw.shape[2:]))
    # Characters not real stay unobserved; real ones now have a history.
    partner = apply_actions(scene.partner, scene.units, actions)
    # Only real characters have partners (a real one grouped with a filler dances alone).
    partner = jnp.where((scene.real > 0) & (scene.real[jnp.maximum(partner, 0)] > 0) & (partner >= 0), partner, -1)
    # Memory keeps whom the action grouped each character with (a filler too): the same re-grouping
    # reads back from it as long as the units stay the same.
    grouped = apply_actions(jnp.full_like(scene.partner, -1), scene.units, actions)
    memory = jnp.concatenate([grouped[:, None], scene.memory[:, :-1]], axis=1)
    # The first clip (nobody observed yet) leaves the clip count at 0.
    clip = scene.clip + jnp.any(scene.observed > 0).astype(jnp.int32)
    scene = Scene(new_window, scene.real, scene.real, scene.units, partner, memory, clip)
    return scene, new_window[:, config.observed:], raw_window[:, config.observed:]


def placement_frames(characters: int, capacity: int, spacing: float = PAIR_SPACING, facing: str = "random",
                     key: jax.Array | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Where pairs start: pair p of the scene on a square grid with ``spacing`` metres.

    facing: "random" (uniform yaw per pair), "centre" (every pair's A faces the grid centre)
    or "same" (all face +Z). -> (yaw ``[C // 2]``, origin ``[C // 2, 3]``) per pair slot. The
    grid depends only on the sizes (numpy); a random yaw is drawn with ``key`` as a jax array, so
    a scene start traces under ``jit``/``vmap`` over keys.
    """
    pairs = capacity // 2
    side = math.ceil(math.sqrt(pairs))
    grid = np.array([(i % side, i // side) for i in range(pairs)], np.float32) * spacing
    grid -= grid[: max(1, math.ceil(characters / 2))].mean(axis=0)
    origin = np.stack([grid[:, 0], np.zeros(pairs, np.float32), grid[:, 1]], axis=-1)
    if facing == "random":
        key = jax.random.PRNGKey(0) if key is None else key
        return jax.random.uniform(key, (pairs,), minval=-np.pi, maxval=np.pi), origin.astype(np.float32)
    if facing == "centre":
        yaw = np.arctan2(-origin[:, 0], -origin[:, 2])
    elif facing == "same":
        yaw = np.zeros(pairs, np.float32)
    else:
        raise ValueError(f"facing must be random, centre or same, got {facing!r}")
    return yaw.astype(np.float32), origin.astype(np.float32)


def empty_scene(characters: int, config: SpaceConfig, capacity: int | None = None,
                spacing: float = PAIR_SPACING) -> tuple[Scene, np.ndarray]:
    """A scene of ``characters`` real slots (of ``capacity``), nobody observed yet, paired
    (0,1), (2,3), ...; the units are formed greedily from the pairs' places on the start grid
    (:func:`placement_frames` with ``spacing``). -> (scene, real ``[C]``)."""
    if characters < 2:
        raise ValueError(f"a scene needs at least 2 characters, got {characters}")
    capacity = capacity_for(characters) if capacity is None else capacity
    if capacity % 4 or capacity < characters:
        raise ValueError(f"capacity {capacity} must be a multiple of 4 and at least {characters}")
    real = (np.arange(capacity) < characters).astype(np.float32)
    partner = np.arange(capacity) ^ 1  # (0,1), (2,3), ...
    partner = np.where(real[partner] > 0, partner, -1)
    partner = np.where(real > 0, partner, -1).astype(np.int32)
    _, origin = placement_frames(characters, capacity, spacing, facing="same")
    grid = origin[np.arange(capacity) // 2][:, [0, 2]]  # both of a pair stand at its grid point
    units = form_units(jnp.asarray(grid), jnp.asarray(real), jnp.asarray(partner))
    window = jnp.zeros((capacity, config.window, rep.FEATURE_DIM), jnp.float32)
    partner = jnp.asarray(partner)
    return Scene(window, jnp.asarray(real), jnp.zeros(capacity, jnp.float32), units, partner,
                 fresh_memory(partner), jnp.int32(0)), real


def first_clip_frames(yaw: np.ndarray, origin: np.ndarray, units: jax.Array | None = None,
                      actions: jax.Array | None = None) -> rep.CanonicalFrame:
    """Per-unit, per-group-slot frames ``[U, 4]`` for a scene's first clip: each group stands
    where its first member's pair slot was placed (pair ``p`` of :func:`placement_frames` holds
    slots 2p and 2p + 1); unused group slots get group slot 0's frame.

    yaw ``[C // 2]``, origin ``[C // 2, 3]``; units ``[U, 4]`` (default consecutive: unit u holds
    pairs 2u and 2u + 1); actions ``[U]`` each unit's grouping (default 0, the pairs (0,1), (2,3)).
    """
    yaw, origin = jnp.asarray(yaw, jnp.float32), jnp.asarray(origin, jnp.float32)
    u = yaw.shape[0] // 2
    units = jnp.arange(4 * u, dtype=jnp.int32).reshape(u, 4) if units is None else jnp.asarray(units, jnp.int32)
    actions = jnp.zeros((u,), jnp.int32) if actions is None else jnp.asarray(actions, jnp.int32)
    chex.assert_shape(units, (u, 4))
    chex.assert_shape(actions, (u,))
    groups = jnp.asarray(G.REGROUPINGS)[actions]  # [U, 4 group slots, 2] local members
    first = jnp.where(jnp.asarray(G.SLOT_VALID)[actions], groups[..., 0], groups[:, :1, 0])  # [U, 4]
    pair = jnp.take_along_axis(units, jnp.maximum(first, 0), axis=1) // 2
    return rep.CanonicalFrame(yaw[pair], origin[pair])


def place_window(template: jax.Array, yaw, origin) -> jax.Array:
    """A canonical window ``[2, W, 262]`` moved so that its A starts at ``origin`` facing
    ``yaw``. -> world features ``[2, W, 262]``."""
    return rep.features_to_world(template, rep.CanonicalFrame(jnp.asarray(yaw, jnp.float32),
                                                              jnp.asarray(origin, jnp.float32)))


def add_characters(scene: Scene, count: int, templates: jax.Array, yaw: np.ndarray, origin: np.ndarray) -> Scene:
    """Newcomers join a running scene in pairs (host-side: between clips).

    They take the first free slots; pair k of the newcomers stands where ``templates[k]``
    (canonical windows ``[count // 2, 2, W, 262]``, e.g. from the environment's bank) puts it
    after placing it at ``(yaw[k], origin[k])``. That window only gives their group its frame:
    newcomers are unobserved in their first clip. Earlier characters keep their windows, and
    the planning units are re-formed by the greedy strategy (pairs stay together). Earlier
    characters keep their memory; a newcomer's starts with its partner. -> the new scene.
    """
    if count < 1 or count % 2:
        raise ValueError(f"characters join in pairs: count must be a positive even number, got {count}")
    real = np.asarray(scene.real) > 0
    free = np.nonzero(~real)[0]
    if len(free) < count:
        raise ValueError(f"scene has {len(free)} free slots, cannot add {count} characters "
                         f"(make the scene with a larger capacity)")
    slots = free[:count]
    window = scene.window
    partner = np.asarray(scene.partner).copy()
    for k in range(count // 2):
        a, b = int(slots[2 * k]), int(slots[2 * k + 1])
        placed = place_window(templates[k], yaw[k], origin[k])
        window = window.at[a].set(placed[0]).at[b].set(placed[1])
        partner[a], partner[b] = b, a
    new_real = real.copy()
    new_real[slots] = True
    observed = np.asarray(scene.observed).copy()
    observed[slots] = 0.0
    new = np.zeros(len(real), bool)
    new[slots] = True
    # The fillers these slots held are gone: nobody was grouped with a newcomer before.
    memory = jnp.where(jnp.asarray(new)[jnp.maximum(scene.memory, 0)] & (scene.memory >= 0), -1, scene.memory)
    memory = jnp.where(jnp.asarray(new)[:, None], fresh_memory(partner, memory.shape[1]), memory)
    scene = Scene(window, jnp.asarray(new_real.astype(np.float32)), jnp.asarray(observed), scene.units,
                  jnp.asarray(partner), memory, scene.clip)
    return scene._replace(units=scene_units(scene))


def random_policy(key: jax.Array, scene: Scene, matchings_only: bool = False) -> jax.Array:
    """Uniformly random re-groupings, one per unit. -> ``[U]``."""
    n = G.NUM_MATCHINGS if matchings_only else G.NUM_ACTIONS
    return jax.random.randint(key, (scene.units.shape[0],), 0, n)


def keep_policy(key: jax.Array, scene: Scene) -> jax.Array:
    """Everyone keeps their partner (the independent-pairs baseline's grouping)."""
    return unit_actions(scene.partner, scene.units)


class SceneClips(NamedTuple):
    """What a rollout records per clip."""

    positions: jax.Array  # [T, C, w, 22, 3] world joint positions of the new frames
    partner: jax.Array  # [T, C] partner table during the clip
    actions: jax.Array  # [T, U]
    raw_positions: jax.Array  # [T, C, w, 22, 3] the same before seam blending (as the model made them)
    rotations: jax.Array | None = None  # [T, C, w, 21, 6] the model's 6D local rotations of joints 1..21


def clip_rotations(features: jax.Array) -> jax.Array:
    """``[..., 262]`` features -> the 6D local rotations of joints 1..21, ``[..., 21, 6]``."""
    return features[..., rep.ROTATIONS].reshape(features.shape[:-1] + (21, 6))


def rollout(net: Net, key: jax.Array, scene: Scene, clips: int, policy, config: SpaceConfig,
            mesh=None, progress=None, *, reform_every: int = REFORM_EVERY,
            met_penalty_m: float = MET_PENALTY_M, reach_m: float = REACH_M) -> tuple[Scene, SceneClips]:
    """``clips`` clips of a scene as one ``lax.scan`` (jit and ``vmap`` over keys/scenes freely).

    policy: pure ``(key, scene) -> actions [U]``. A unit holding a character in its first clip
    keeps its grouping (newcomers dance their first clip with the partner they came with), and so
    does a unit whose dancers stand farther apart than ``reach_m`` (static; :func:`out_of_reach`,
    0: no limit), whatever the policy chose.
    mesh: optional device mesh over which each clip's units are split (see :func:`scene_clip`).
    progress: optional host function called with each finished clip's index (a progress bar).
    reform_every: static; before a clip whose index (``scene.clip``, 0 for the first after the
    start) is a multiple of it, the units are re-formed (:func:`scene_units`); 0: never. The
    scene's ``units`` are the ones its last clip was generated with. met_penalty_m: static; see
    :func:`form_units` (0: distance alone, the paper's strategy).
    """
    if reform_every < 0:
        raise ValueError(f"rollout: reform_every must be >= 0 clips, got {reform_every}")
    check_metres(reach_m, "rollout: reach_m", " (0: no limit)")

    def body(scene, k):
        if progress is not None:
            k, index = k
        scene = reform_units(scene, reform_every, met_penalty_m)
        k_pol, k_gen = jax.random.split(k)
        current = unit_actions(scene.partner, scene.units)
        chosen = within_reach(scene, policy(k_pol, scene), reach_m)
        first = ((scene.real > 0) & (scene.observed == 0))[scene.units].any(axis=1)
        actions = jnp.where(first, current, chosen)
        scene, new, raw = scene_clip(net, k_gen, scene, actions, config, mesh=mesh)
        if progress is not None:
            jax.debug.callback(progress, index, ordered=True)
        return scene, SceneClips(rep.features_to_positions(new), scene.partner, actions, rep.features_to_positions(raw),
                                 clip_rotations(new))

    keys = jax.random.split(key, clips)
    return jax.lax.scan(body, scene, keys if progress is None else (keys, jnp.arange(clips)))


def start_scene(net: Net, key: jax.Array, characters: int, config: SpaceConfig, capacity: int | None = None,
                spacing: float = PAIR_SPACING, facing: str = "random") -> tuple[Scene, SceneClips]:
    """A new scene: pairs placed on a grid, grouped into units by distance (:func:`empty_scene`),
    each pair's first clip generated with nothing observed (and the cross-group guidance on).
    -> (scene, the first clip). Pure in ``key``: ``jax.vmap`` it over keys (``characters``,
    ``capacity``, ``spacing``, ``facing`` static)."""
    scene, _ = empty_scene(characters, config, capacity, spacing)
    k_place, k_gen = jax.random.split(key)
    yaw, origin = placement_frames(characters, scene.real.shape[0], spacing, facing, k_place)
    actions = unit_actions(scene.partner, scene.units)  # everyone starts with the partner placed beside
    frames = first_clip_frames(yaw, origin, scene.units, actions)
    first_config = dataclasses.replace(config, sampler=config.first_clip_sampler)  # maybe more steps
    scene, new, raw = scene_clip(net, k_gen, scene, actions, first_config, frames=frames)
    first = SceneClips(rep.features_to_positions(new)[None], scene.partner[None], actions[None],
                       rep.features_to_positions(raw)[None], clip_rotations(new)[None])
    return scene, first
