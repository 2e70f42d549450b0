"""Planning units: the greedy distance-based formation (pairs never split), re-forming inside a
rollout (every character keeps its window and memory), the per-character novelty memory read as
each unit's recent re-groupings, and newcomers kept with their partner.

Scenes are built by hand (static bodies at chosen places) and generated with a stand-in denoiser
whose x0 is a fixed window, guidance off and one DDIM step, so compilation stays small.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcia.diffusion.net import make_net
from mcia.interaction import groups as G
from mcia.interaction import scene as SC
from test_interaction import CFG, H, STATS01, W, canonical_pair, character, world_hips

FAST = dataclasses.replace(CFG, guidance=dataclasses.replace(CFG.guidance, enabled=False),
                           sampler=dataclasses.replace(CFG.sampler, num_steps=1))


def template_apply(params, x, t, c):
    """A stand-in denoiser whose x0 is always the window ``params`` (canonical, normalised)."""
    return jnp.broadcast_to(params, x.shape)


@pytest.fixture(scope="module")
def net():
    return make_net(template_apply, jnp.asarray(canonical_pair()), STATS01, 0, 1)


@functools.lru_cache(maxsize=None)
def rollout_fn(clips: int, reform_every: int, reach_m: float = SC.REACH_M):
    return jax.jit(lambda n, k, s: SC.rollout(n, k, s, clips, SC.random_policy, FAST, reform_every=reform_every,
                                              reach_m=reach_m))


form = jax.jit(SC.form_units, static_argnums=4)


def action(*pairs) -> int:
    """The action index of a unit-local partition given by its pairs, e.g. ``action((0, 2), (1, 3))``."""
    partner = -np.ones(4, np.int32)
    for a, b in pairs:
        partner[a], partner[b] = b, a
    return G.action_of_partner(partner)


def hand_scene(xs, partner, real, units, memory=None) -> SC.Scene:
    """A running scene whose character ``c`` stands still at ``(xs[c], 0)``, all observed."""
    window = jnp.asarray(np.stack([character([x, 0.0, 0.0], 0.0, W) for x in xs]))
    partner = jnp.asarray(partner, jnp.int32)
    memory = SC.fresh_memory(partner) if memory is None else jnp.asarray(memory, jnp.int32)
    real = jnp.asarray(real, jnp.float32)
    return SC.Scene(window, real, real, jnp.asarray(units, jnp.int32), partner, memory, jnp.int32(0))


def test_greedy_units_hand_made_with_pairs():
    # Pairs (0,7), (1,2), (5,6); singles 3, 4; slot 8 a filler, 9-11 empty. Pair (0,7) opens unit 0
    # (centre x = 1): nearest atoms single 3 (x 1.6, size 1) then pair (1,2) (centre 2.5) does not
    # fit the last place, so single 4 (x 9) takes it. Pair (1,2) opens unit 1 with pair (5,6).
    xs = np.array([0.0, 2.0, 3.0, 1.6, 9.0, 30.0, 31.0, 2.0, 0.0, 0.0, 0.0, 0.0], np.float32)
    hips = np.stack([xs, np.zeros_like(xs)], axis=-1)
    partner = np.array([7, 2, 1, -1, -1, 6, 5, 0, -1, -1, -1, -1], np.int32)
    real = np.array([1] * 8 + [0] * 4)
    np.testing.assert_array_equal(form(hips, real, partner), [[0, 7, 3, 4], [1, 2, 5, 6], [8, 9, 10, 11]])
    # A partner that is not real does not make a pair: 7 then is a single, and fillers fill gaps in order.
    real7 = real.copy()
    real7[7] = 0
    np.testing.assert_array_equal(form(hips, real7, partner), [[0, 3, 1, 2], [4, 5, 6, 7], [8, 9, 10, 11]])


def test_met_penalty_mixes_units_hand_made():
    """Pairs (0,1), (2,3), (4,5), (6,7) at x 0, 1, 5, 6. By distance alone: {(0,1), (2,3)} and
    {(4,5), (6,7)}. If 0 and 2 met lately, a penalty of 10 m makes (2,3) cost 1 + 100 (squared)
    against 25 for (4,5): the units mix; 3 m (1 + 9 < 25) does not. The met matrix is read from
    the characters' memory as a scene holds it."""
    xs = np.array([0.0, 0.0, 1.0, 1.0, 5.0, 5.0, 6.0, 6.0], np.float32)
    hips = np.stack([xs, np.zeros_like(xs)], axis=-1)
    partner = np.array([1, 0, 3, 2, 5, 4, 7, 6], np.int32)
    real = np.ones(8)
    memory = np.asarray(SC.fresh_memory(partner)).copy()
    memory[0, 1], memory[2, 1] = 2, 0  # 0 and 2 danced together a clip ago
    met = SC.met_matrix(jnp.arange(8), jnp.asarray(memory))
    assert float(met[0, 2]) == 1.0 and float(met[0, 4]) == 0.0
    by_distance = [[0, 1, 2, 3], [4, 5, 6, 7]]
    np.testing.assert_array_equal(form(hips, real, partner), by_distance)
    np.testing.assert_array_equal(form(hips, real, partner, met, 3.0), by_distance)
    np.testing.assert_array_equal(form(hips, real, partner, met, 10.0), [[0, 1, 4, 5], [2, 3, 6, 7]])


def test_a_pair_is_never_split():
    rng = np.random.default_rng(0)
    for c, n in ((8, 8), (12, 9), (16, 13), (16, 16)):
        for _ in range(4):
            hips = rng.uniform(-5.0, 5.0, (c, 2)).astype(np.float32)
            order = rng.permutation(n)
            partner = -np.ones(c, np.int32)
            for a, b in order[: 2 * rng.integers(0, n // 2 + 1)].reshape(-1, 2):
                partner[a], partner[b] = b, a
            real = (np.arange(c) < n).astype(np.float32)
            units = np.asarray(form(hips, real, partner))
            assert sorted(units.reshape(-1).tolist()) == list(range(c)), units
            unit_of = np.argsort(units.reshape(-1)) // 4
            for a in range(c):
                if partner[a] >= 0:
                    assert unit_of[a] == unit_of[partner[a]], (units, partner)


def test_scene_start_units_join_neighbouring_pairs():
    """At N = 16 (eight pairs on a 3 x 3 grid 2.5 m apart) every unit's two pairs are grid
    neighbours; consecutive pairs of pairs would put pairs 2 and 3 5.6 m apart."""
    scene, _ = SC.empty_scene(16, FAST)
    _, origin = SC.placement_frames(16, 16, facing="same")
    units = np.asarray(scene.units)
    np.testing.assert_array_equal(units[:, 1] - units[:, 0], 1)  # pairs (2p, 2p + 1), lower slot first
    np.testing.assert_array_equal(units[:, 3] - units[:, 2], 1)
    gap = np.linalg.norm(origin[units[:, 0] // 2] - origin[units[:, 2] // 2], axis=-1)
    np.testing.assert_allclose(gap, SC.PAIR_SPACING, rtol=1e-5)
    np.testing.assert_array_equal(SC.unit_recent(scene), [[0, -1, -1]] * 4)


def test_reforming_keeps_every_characters_window_and_memory(net):
    # Pairs (0,1), (2,3) at x 0 / 1.5 and (4,5), (6,7) at x 20 / 21.5, in units that mix the two places.
    xs = [0.0, 0.4, 1.5, 1.9, 20.0, 20.4, 21.5, 21.9]
    partner = [1, 0, 3, 2, 5, 4, 7, 6]
    n = SC.NO_MEMORY
    # Column 1: 0-2, 1-3, 4-6, 5-7 grouped a clip ago; column 2: 0-3, 1-2; 4-7 have no memory there.
    memory = [[1, 2, 3], [0, 3, 2], [3, 0, 1], [2, 1, 0], [5, 6, n], [4, 7, n], [7, 4, n], [6, 5, n]]
    scene = hand_scene(xs, partner, np.ones(8), [[0, 1, 4, 5], [2, 3, 6, 7]], memory)
    reformed = jax.jit(lambda s: s._replace(units=SC.scene_units(s)))(scene)
    np.testing.assert_array_equal(reformed.units, [[0, 1, 2, 3], [4, 5, 6, 7]])
    np.testing.assert_array_equal(reformed.window, scene.window)
    np.testing.assert_array_equal(reformed.memory, scene.memory)
    # The memory reads back in the new units' slot order.
    np.testing.assert_array_equal(jax.jit(SC.unit_recent)(reformed),
                                  [[0, action((0, 2), (1, 3)), action((0, 3), (1, 2))],
                                   [0, action((0, 2), (1, 3)), -1]])
    # Inside a rollout: the clip is generated in the new units, each character continuing its own history.
    after, clips = rollout_fn(1, 1)(net, jax.random.PRNGKey(0), scene)
    np.testing.assert_array_equal(after.units, reformed.units)
    np.testing.assert_allclose(after.window[:, :H], scene.window[:, -H:], atol=2e-4)
    np.testing.assert_array_equal(after.memory[:, 1:], scene.memory[:, :-1])
    grouped = SC.apply_actions(jnp.full(8, -1, jnp.int32), after.units, clips.actions[0])
    np.testing.assert_array_equal(after.memory[:, 0], grouped)
    np.testing.assert_array_equal(SC.unit_recent(after)[:, 0], clips.actions[0])
    # Without re-forming the units stay as they were.
    kept, _ = rollout_fn(2, 0)(net, jax.random.PRNGKey(0), scene)
    np.testing.assert_array_equal(kept.units, scene.units)


def test_unit_recent_equals_the_per_unit_record_without_reforming(net):
    """What the scene used to keep per unit ([U, K]: its current grouping, then each clip's action
    pushed in front) is what the characters' memory reads back when the units stay."""
    xs = [0.0, 0.4, 1.5, 1.9, 20.0, 20.4, 21.5, 21.9]
    units = [[0, 2, 4, 6], [1, 3, 5, 7]]  # not the greedy ones: re-forming would change them
    scene = hand_scene(xs, [2, 3, 0, 1, -1, -1, -1, -1], np.ones(8), units)
    current = np.asarray(SC.unit_actions(scene.partner, scene.units))
    np.testing.assert_array_equal(current, [action((0, 1)), action((0, 1))])
    after, clips = rollout_fn(2, 0)(net, jax.random.PRNGKey(3), scene)
    actions = np.asarray(clips.actions)  # [2, U]
    expected = np.stack([actions[1], actions[0], current], axis=1)
    np.testing.assert_array_equal(jax.jit(SC.unit_recent)(after), expected)
    np.testing.assert_array_equal(after.units, units)


def test_newcomer_pair_stays_together_in_its_first_clip(net):
    # Pair (0,1) at x 0; singles 2 (x 5) and 3 (x 100). The newcomers 4 (x 5.5) and 5 (0.8 m in
    # front of it) are nearer to unit (0,1) one by one than 3 is: grouped by character they
    # would be split; as a pair they fill a unit of their own.
    xs = [0.0, 0.5, 5.0, 100.0, 0.0, 0.0, 0.0, 0.0]
    scene = hand_scene(xs, [1, 0, -1, -1, -1, -1, -1, -1], [1, 1, 1, 1, 0, 0, 0, 0],
                       [[0, 1, 2, 3], [4, 5, 6, 7]])
    scene = scene._replace(observed=scene.real)
    template = jnp.asarray(canonical_pair())[None]
    joined = SC.add_characters(scene, 2, template, np.array([0.0]), np.array([[5.5, 0.0, 0.0]]))
    np.testing.assert_allclose(world_hips(joined.window[4:6, -1:])[:, 0, 0], [5.5, 5.5], atol=0.1)
    np.testing.assert_array_equal(joined.units, [[0, 1, 2, 3], [4, 5, 6, 7]])
    # Earlier characters keep their memory; the newcomers' starts with each other.
    np.testing.assert_array_equal(joined.memory[:4], scene.memory[:4])
    n = SC.NO_MEMORY
    np.testing.assert_array_equal(joined.memory[4:6], [[5, n, n], [4, n, n]])
    after, clips = rollout_fn(1, 1)(net, jax.random.PRNGKey(1), joined)
    assert int(clips.partner[0, 4]) == 5 and int(clips.partner[0, 5]) == 4, "newcomers' first clip: together"
    np.testing.assert_array_equal(after.observed, [1] * 6 + [0] * 2)
    np.testing.assert_array_equal(SC.unit_recent(after)[1], [clips.actions[0, 1], action((0, 1)), -1])


def test_a_unit_out_of_reach_keeps_its_grouping_hand_made(net):
    """Unit 0: pairs (0,1), (2,3) at x 0 / 0.4 and 1.5 / 1.9, 1.9 m across. Unit 1: pairs (4,5),
    (6,7) at x 10 / 10.4 and 15 / 15.4, but 7 is a filler: its real dancers span 10 .. 15, 5 m.
    With the 4 m limit unit 1 keeps its grouping whatever the policy says, unit 0 does not; with
    no limit (0) neither does; and a rollout carries the limit out for random re-grouping."""
    xs = [0.0, 0.4, 1.5, 1.9, 10.0, 10.4, 15.0, 15.4]
    real = [1, 1, 1, 1, 1, 1, 1, 0]
    scene = hand_scene(xs, [1, 0, 3, 2, 5, 4, -1, -1], real, [[0, 1, 2, 3], [4, 5, 6, 7]])
    # Pelvises stand where the hand placed them, up to the test body's offset (the same for all).
    hips = world_hips(scene.window[:, -1:])[:, 0, 0]
    np.testing.assert_allclose(SC.unit_spread(scene), [hips[3] - hips[0], hips[6] - hips[4]], atol=1e-5)
    np.testing.assert_allclose(SC.unit_spread(scene), [1.9, 5.0], atol=1e-5)
    np.testing.assert_array_equal(SC.out_of_reach(scene, 4.0), [False, True])
    np.testing.assert_array_equal(SC.out_of_reach(scene, 6.0), [False, False])
    np.testing.assert_array_equal(SC.out_of_reach(scene, 0.0), [False, False])
    swap = jnp.full((2,), action((0, 2), (1, 3)), jnp.int32)
    current = SC.unit_actions(scene.partner, scene.units)
    assert int(current[1]) == action((0, 1)) != int(swap[1])
    np.testing.assert_array_equal(jax.jit(SC.within_reach, static_argnums=2)(scene, swap, 4.0), [swap[0], current[1]])
    np.testing.assert_array_equal(jax.jit(SC.within_reach, static_argnums=2)(scene, swap, 0.0), swap)
    with pytest.raises(ValueError, match="reach_m must be >= 0"):
        SC.rollout(net, jax.random.PRNGKey(0), scene, 1, SC.random_policy, FAST, reach_m=-1.0)
    limited, free = [], []
    for seed in range(6):
        _, clips = rollout_fn(1, 0, 4.0)(net, jax.random.PRNGKey(seed), scene)
        limited.append(np.asarray(clips.actions[0]))
        _, clips = rollout_fn(1, 0, 0.0)(net, jax.random.PRNGKey(seed), scene)
        free.append(np.asarray(clips.actions[0]))
    limited, free = np.stack(limited), np.stack(free)
    np.testing.assert_array_equal(limited[:, 1], int(current[1]))
    np.testing.assert_array_equal(limited[:, 0], free[:, 0])  # unit 0 is within reach: the same draws
    assert (free[:, 1] != int(current[1])).any(), "random re-grouping changes an unlimited unit"
