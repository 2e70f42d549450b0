"""The coordinatable interaction space: the re-grouping tables, guided unit clips,
virtual partners and imaginary fillers, scenes of any size, the planner's environment, and the
generate entry point (its outputs and its argument checks).

Everything model-driven runs a tiny denoiser (width 32, one block) with random parameters on
windows of H = 4 observed + w = 6 new frames and 2 DDIM steps. Compilation dominates the cost,
so each compiled function is built once (``functools.lru_cache`` / module fixtures) and shared.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from denoiser_helpers import random_denoiser_params
from mcia import checkpoint
from mcia import representation as rep
from mcia.data.skeleton import FPS, LEFT_HIP, LEFT_SHOULDER, NUM_JOINTS, PELVIS, RIGHT_HIP, RIGHT_SHOULDER
from mcia.diffusion.denoiser import DenoiserConfig, InteractionDenoiser
from mcia.diffusion.net import make_net
from mcia.diffusion.sampler import SamplerConfig
from mcia.evaluation import scene_metrics as sm
from mcia.interaction import env as E
from mcia.interaction import groups as G
from mcia.interaction import guidance as GD
from mcia.interaction import scene as SC
from mcia.interaction import space as S

REPO = Path(__file__).resolve().parents[1]
H, NEW = 4, 6
W = H + NEW
# Guidance strong enough to dominate the random tiny model's output.
# A 6-frame clip: the rigid step reaches its full size 2 frames after the seam. Positions as
# predicted: the random tiny model's velocities (unit stats) are metres per frame of noise.
CFG = S.SpaceConfig(observed=H, new=NEW, seam_blend=NEW, first_clip_steps=0, sampler=SamplerConfig(num_steps=2, decode="positions"),
                    guidance=GD.GuidanceConfig(guidance_scale=20.0, acc_weight=0.0, guidance_ramp=2))
TINY = DenoiserConfig(width=32, blocks=1, heads=2, ffn=64, max_frames=16, num_motion_types=1, dropout=0.0)
NO_EXTERNAL = GD.Targets(jnp.zeros((0, W, 2)), jnp.zeros((0,)))
STATS01 = rep.NormStats(np.zeros(rep.FEATURE_DIM, np.float32), np.ones(rep.FEATURE_DIM, np.float32))

variants = pytest.mark.parametrize("variant", [lambda f: f, jax.jit], ids=["eager", "jit"])


def assert_finite(tree):
    for leaf in jax.tree_util.tree_leaves(tree):
        assert np.all(np.isfinite(np.asarray(leaf))), "NaN or inf in an output"


# --------------------------------------------------------------------------- hand-made motion


def _body() -> np.ndarray:
    """A static skeleton ``[22, 3]`` at the origin facing +Z (left side at +X)."""
    body = np.zeros((NUM_JOINTS, 3), np.float32)
    body[:, 1] = np.linspace(0.9, 1.6, NUM_JOINTS)  # pelvis (joint 0) at 0.9 m
    body[LEFT_HIP, 0], body[RIGHT_HIP, 0] = 0.1, -0.1
    body[LEFT_SHOULDER, 0], body[RIGHT_SHOULDER, 0] = 0.18, -0.18
    return body


def character(origin, yaw: float, frames: int = H, drift=(0.0, 0.0, 0.0)) -> np.ndarray:
    """World features ``[frames, 262]`` of the static body at ``origin`` facing ``yaw``, drifting."""
    body = rep.rotate_y(jnp.asarray(_body()), jnp.float32(yaw)) + jnp.asarray(origin, jnp.float32)
    t = jnp.arange(frames + 1, dtype=jnp.float32)[:, None, None]
    positions = body[None] + t * jnp.asarray(drift, jnp.float32)
    return np.asarray(rep.motion_to_features(positions, None))


def unit_history(*placements) -> jnp.ndarray:
    """``[4, H, 262]`` from four ``(origin, yaw)`` placements."""
    return jnp.asarray(np.stack([character(o, y) for o, y in placements]))


def canonical_pair(frames: int = W, speed: float = 0.01) -> np.ndarray:
    """A canonical two-person window ``[2, frames, 262]``: A at the origin facing +Z, B 0.8 m in
    front facing A, both drifting ``speed`` metres a frame."""
    a = character([0.0, 0.0, 0.0], 0.0, frames, drift=(0.0, 0.0, speed))
    b = character([0.0, 0.0, 0.8], np.pi, frames, drift=(speed, 0.0, 0.0))
    return np.stack([a, b])


def world_hips(features) -> np.ndarray:
    return np.asarray(GD.hips_xz(jnp.asarray(features)))


# --------------------------------------------------------------------------- shared compiled pieces


def random_params(config: DenoiserConfig, seed: int = 0):
    return random_denoiser_params(config, W, seed)


_MODULE = InteractionDenoiser(TINY)


def tiny_apply(params, x, t, c):
    return _MODULE.apply(params, x, t, c, deterministic=True)


def template_apply(params, x, t, c):
    """A stand-in denoiser whose x0 is always the window ``params`` (canonical, normalised)."""
    return jnp.broadcast_to(params, x.shape)


@pytest.fixture(scope="module")
def net():
    return make_net(tiny_apply, random_params(TINY), STATS01, motion_type=0, null_type=TINY.null_motion_type)


@pytest.fixture(scope="module")
def template_net():
    return make_net(template_apply, jnp.asarray(canonical_pair()), STATS01, 0, 1)


@functools.lru_cache(maxsize=None)
def clip_fn(config: S.SpaceConfig):
    """Jitted ``(net, key, history, real, action) -> UnitClip`` without external targets."""
    return jax.jit(lambda n, k, h, r, a: S.unit_clip(n, k, h, r, a, NO_EXTERNAL, config))


@functools.lru_cache(maxsize=None)
def first_clip_fn():
    """Jitted ``(net, key, scene, actions, frames) -> (scene, new, raw)``: a scene's first clip."""
    return jax.jit(lambda n, k, s, a, f: SC.scene_clip(n, k, s, a, CFG, frames=f))


@functools.lru_cache(maxsize=None)
def start_fn():
    return jax.jit(SC.start_scene, static_argnums=(2, 3), static_argnames=("capacity", "facing"))


@functools.lru_cache(maxsize=None)
def rollout_fn():
    return jax.jit(lambda n, k, s: SC.rollout(n, k, s, 1, SC.random_policy, CFG))


def _order(order: str, guidance: bool = True, smooth: float | None = None) -> S.SpaceConfig:
    g = dataclasses.replace(CFG.guidance, enabled=guidance)
    if smooth is not None:
        g = dataclasses.replace(g, guidance_smooth=smooth)
    return dataclasses.replace(CFG, order=order, guidance=g)


# =========================================================================== re-grouping tables


def _set_partitions(items):
    """All set partitions of ``items`` (independent of the module under test)."""
    if not items:
        yield []
        return
    first, rest = items[0], items[1:]
    for part in _set_partitions(rest):
        for i in range(len(part)):
            yield part[:i] + [[first] + part[i]] + part[i + 1:]
        yield [[first]] + part


def _table_partition(a: int) -> frozenset:
    blocks = []
    for s in range(G.MAX_GROUPS):
        if G.SLOT_VALID[a, s]:
            i, j = G.REGROUPINGS[a, s]
            blocks.append(frozenset([int(i)] if j == G.VIRTUAL else [int(i), int(j)]))
        else:
            assert tuple(G.REGROUPINGS[a, s]) == (G.UNUSED, G.UNUSED)
    return frozenset(blocks)


def test_regroupings_are_exactly_the_ten_partitions():
    expected = {frozenset(frozenset(b) for b in p) for p in _set_partitions([0, 1, 2, 3])
                if all(1 <= len(b) <= 2 for b in p)}
    assert len(expected) == 10 == G.NUM_ACTIONS
    table = [_table_partition(a) for a in range(G.NUM_ACTIONS)]
    assert len(set(table)) == 10 and set(table) == expected
    assert table == [frozenset(frozenset(b) for b in p) for p in G.PARTITIONS]
    pairs = [sum(len(b) == 2 for b in p) for p in table]
    assert pairs == [2] * 3 + [1] * 6 + [0], "matchings first, then one pair, then all singles"
    assert G.NUM_MATCHINGS == 3 and G.SLOT_VALID.sum(axis=1).tolist() == [2] * 3 + [3] * 6 + [4]


def test_partner_and_slot_tables_agree_with_the_groups():
    for a in range(G.NUM_ACTIONS):
        for block in _table_partition(a):
            b = sorted(block)
            if len(b) == 2:
                assert G.PARTNER[a, b[0]] == b[1] and G.PARTNER[a, b[1]] == b[0]
            else:
                assert G.PARTNER[a, b[0]] == -1
        for c in range(4):
            s, k = G.SLOT_OF[a, c], G.SIDE_OF[a, c]
            assert G.SLOT_VALID[a, s] and G.REGROUPINGS[a, s, k] == c
            if G.PARTNER[a, c] == -1:  # a single is side A; its side B is the virtual partner
                assert k == 0 and G.REGROUPINGS[a, s, 1] == G.VIRTUAL
        assert G.action_of_partner(G.PARTNER[a]) == a
    with pytest.raises(ValueError, match="not a partition"):
        G.action_of_partner(np.array([1, 2, 0, -1]))


def test_block_membership_sums_block_scores():
    assert G.BLOCK_MEMBERSHIP.shape == (G.NUM_ACTIONS, G.NUM_BLOCKS) == (10, 10)
    index = {tuple(b): i for i, b in enumerate(G.BLOCKS.tolist())}
    assert len(index) == 10 and all(tuple(b) in index for b in itertools.combinations(range(4), 2))
    scores = np.random.default_rng(0).normal(size=G.NUM_BLOCKS)
    for a in range(G.NUM_ACTIONS):
        members = np.nonzero(G.BLOCK_MEMBERSHIP[a])[0]
        covered = sorted(c for m in members for c in G.BLOCKS[m] if c >= 0)
        assert covered == [0, 1, 2, 3], f"action {a}: its blocks do not partition the unit"
        expected = sum(scores[index[tuple(sorted(b)) if len(b) == 2 else (next(iter(b)), G.VIRTUAL)]]
                       for b in _table_partition(a))
        np.testing.assert_allclose(G.BLOCK_MEMBERSHIP[a] @ scores, expected, rtol=1e-6)


def test_permuted_action_is_a_group_action():
    perms = [tuple(p) for p in G.PERMUTATIONS.tolist()]
    assert len(set(perms)) == 24
    pa = G.PERMUTED_ACTION
    np.testing.assert_array_equal(pa[perms.index((0, 1, 2, 3))], np.arange(10))
    for p, perm in enumerate(perms):
        assert sorted(pa[p].tolist()) == list(range(10)), "each permutation permutes the actions"
        for a in range(10):  # the image of a partition is its blocks mapped through perm
            image = frozenset(frozenset(perm[c] for c in b) for b in _table_partition(a))
            assert _table_partition(pa[p, a]) == image
        for q, qerm in enumerate(perms):  # first q then p == the composite p(q(c))
            r = perms.index(tuple(perm[qerm[c]] for c in range(4)))
            np.testing.assert_array_equal(pa[r], pa[p][pa[q]])


def test_transitions_count_partner_changes():
    assert int(G.transitions(np.int32(0), np.int32(0))) == 0
    assert int(G.transitions(np.int32(0), np.int32(1))) == 4  # (01)(23) -> (02)(13)
    assert int(G.transitions(np.int32(0), np.int32(3))) == 2  # (01)(23) -> (01) 2 3
    np.testing.assert_array_equal(G.transitions(np.array([0, 9]), np.array([9, 9])), [4, 0])


# =========================================================================== metrics


def _still(hips_xz, frames=3) -> np.ndarray:
    """Positions ``[C, frames, 22, 3]`` of characters standing at the given (x, z)."""
    hips = np.asarray(hips_xz, np.float32)
    pos = np.zeros((len(hips), frames, NUM_JOINTS, 3), np.float32)
    pos[..., 0] = hips[:, None, None, 0]
    pos[..., 2] = hips[:, None, None, 1]
    return pos


def test_scene_metrics_ignore_non_real_slots():
    hip_distance, close_share = jax.jit(sm.hip_distance), jax.jit(sm.non_partner_close_share)
    real = jnp.array([1.0, 1.0, 1.0, 0.0])
    pos = _still([[0, 0], [1, 0], [0, 2], [0.1, 0]])  # slot 3 (imaginary) stands on character 0
    partner = jnp.tile(jnp.array([1, 0, -1, -1]), (3, 1))
    hd = float(hip_distance(jnp.asarray(pos), real))
    assert hd == pytest.approx((1 + 2 + np.sqrt(5)) / 3, rel=1e-5)
    assert hd == pytest.approx(float(hip_distance(jnp.asarray(pos[:3]), jnp.ones(3))), rel=1e-6)
    assert float(close_share(jnp.asarray(pos), partner, real)) == 0.0
    # The same scene with slot 3 real: it is close to a non-partner.
    assert float(close_share(jnp.asarray(pos), partner, jnp.ones(4))) > 0.0
    moved = pos.copy()
    moved[3] = _still([[50.0, 50.0]])[0]
    assert float(hip_distance(jnp.asarray(moved), real)) == pytest.approx(hd, rel=1e-6)
    close = pos.copy()
    close[2, 1] = _still([[0.2, 0.0]], frames=1)[0, 0]  # character 2 brushes 0 at frame 1
    assert float(close_share(jnp.asarray(close), partner, real)) == pytest.approx(1 / 6)
    _, _, weight = sm.distance_samples(jnp.asarray(pos), partner, real)
    assert float(jnp.sum(weight[3])) == 0.0 and float(jnp.sum(weight[:, 3])) == 0.0


def test_new_pairs_on_a_hand_made_sequence():
    partner = jnp.array([
        [1, 0, 3, 2],  # (01)(23)
        [2, 3, 0, 1],  # (02)(13): two new pairs
        [2, -1, 0, -1],  # (02) kept, 1 and 3 single: none
        [1, 0, 3, 2],  # (01)(23): two new again
        [1, 0, 3, 2],  # unchanged: none
    ])
    assert int(sm.new_pairs(partner, jnp.ones(4))) == 4
    assert int(sm.new_pairs(partner[:2], jnp.ones(4))) == 2
    assert int(sm.new_pairs(partner[1:3], jnp.ones(4))) == 0


# =========================================================================== guidance targets


def test_guidance_objective_ignores_invalid_targets():
    window = jnp.asarray(canonical_pair())
    frame = rep.identity_frame()
    on_top = jnp.zeros((1, W, 2))  # a target on A's hips
    far = jnp.full((1, W, 2), 30.0)

    objective = jax.jit(lambda hips, valid, real: GD.guidance_objective(window, frame, real, GD.Targets(hips, valid),
                                                                       STATS01, CFG.observed, CFG.guidance))

    def j(hips, valid, real=jnp.ones(2)):
        return float(objective(hips, valid, real))

    assert j(on_top, jnp.zeros(1)) == 0.0
    assert j(far, jnp.ones(1)) == pytest.approx(CFG.guidance.tau, rel=1e-5), "capped at tau"
    assert j(on_top, jnp.ones(1)) < 0.5 * CFG.guidance.tau
    assert j(jnp.concatenate([far, on_top]), jnp.array([1.0, 0.0])) == pytest.approx(CFG.guidance.tau, rel=1e-5)
    # Only real members are measured: B alone (0.8 m from the target) scores more than A and B
    # together (A stands on it).
    assert j(on_top, jnp.ones(1), jnp.array([0.0, 1.0])) > j(on_top, jnp.ones(1))


def test_partner_pull_is_a_hinge_on_the_partners_distance():
    """lambda_partner's term on a hand-made pair standing 0.8 m apart in every frame: minus the
    metres beyond partner_distance, averaged over the generated frames; nothing for a virtual
    partner; its gradient moves B towards A."""
    window = jnp.asarray(canonical_pair(speed=0.0))  # A at the origin, B 0.8 m in front (+z)
    frame = rep.identity_frame()
    none = GD.Targets(jnp.zeros((0, W, 2)), jnp.zeros((0,)))

    def config(weight, distance):
        return dataclasses.replace(CFG.guidance, hip_weight=0.0, acc_weight=0.0, partner_weight=weight,
                                   partner_distance=distance)

    objective = jax.jit(lambda x, r, g: GD.guidance_objective(x, frame, r, none, STATS01, CFG.observed, g),
                        static_argnums=2)

    def j(weight, distance, real=jnp.ones(2), x=window):
        return objective(x, real, config(weight, distance))

    assert float(j(1.0, 0.5)) == pytest.approx(-0.3, abs=1e-4)
    assert float(j(2.0, 0.5)) == pytest.approx(-0.6, abs=2e-4)
    assert float(j(1.0, 0.9)) == 0.0, "within partner_distance: no pull"
    assert float(j(1.0, 0.5, jnp.array([1.0, 0.0]))) == 0.0, "a virtual partner is not pulled"
    assert not dataclasses.replace(CFG.guidance, hip_weight=0.0, acc_weight=0.0).active
    assert config(1.0, 0.5).active
    grad = jax.grad(lambda x: j(1.0, 0.5, x=x))(window)
    pelvis_z = rep.POSITIONS.start + 3 * PELVIS + 2
    assert float(grad[1, -1, pelvis_z]) < 0.0 < float(grad[0, -1, pelvis_z]), "B pulled back towards A, A towards B"
    assert float(jnp.abs(grad[:, : CFG.observed]).max()) == 0.0, "observed frames are not pulled"


@variants
def test_unit_and_external_targets_exclude_non_real(variant):
    hips = jnp.arange(4 * W * 2, dtype=jnp.float32).reshape(4, W, 2)
    external = GD.Targets(jnp.zeros((3, W, 2)), jnp.array([1.0, 0.0, 1.0]))
    members = jnp.array([2, G.VIRTUAL])  # a single and its virtual partner
    t = variant(S._unit_targets)(hips, jnp.array([1.0, 1.0, 0.0, 0.0]), members, external)
    np.testing.assert_array_equal(t.valid, [1, 1, 0, 0, 1, 0, 1])  # own member and ungenerated out
    assert t.hips.shape == (7, W, 2)
    t = variant(S._unit_targets)(hips, jnp.ones(4), jnp.array([0, 3]), external)
    np.testing.assert_array_equal(t.valid[:4], [0, 1, 1, 0])
    # Scene level: 8 slots, slots 6 and 7 imaginary; units (0, 1, 2, 3), (4, 5, 6, 7).
    window = jnp.asarray(np.stack([character([float(i), 0, 0], 0.0, W) for i in range(8)]))
    real = jnp.array([1.0] * 6 + [0.0] * 2)
    units = jnp.arange(8).reshape(2, 4)
    ext = variant(lambda w, r, u: SC.external_targets(w, r, u, CFG))(window, real, units)
    np.testing.assert_array_equal(ext.valid, [[0, 0, 0, 0, 1, 1, 0, 0], [1, 1, 1, 1, 0, 0, 0, 0]])
    np.testing.assert_allclose(ext.hips[0, 5, :H], world_hips(window[5, -H:]), atol=1e-6)
    np.testing.assert_allclose(ext.hips[0, 5, H:], np.repeat(world_hips(window[5, -1:]), NEW, 0), atol=1e-6)


def _probe_scene(case: str, flip: bool):
    """History, realness and action for the target probes (see the test below). Character 1
    (single, at z = 1.5) is 0.7 m from the spot 0.8 m in front of character 0 and more than tau
    from everything else; ``flip`` turns character 0 around, moving that spot 1.6 m away."""
    yaw0 = np.pi if flip else 0.0
    front = [0.0, 0.0, -0.8 if flip else 0.8]
    if case == "virtual":  # (2, 3) far away; 0 and 1 single: 0's virtual partner stands at `front`
        placements = [([0, 0, 0], yaw0), ([0, 0, 1.5], np.pi / 2), ([20, 0, 0], 0.0), ([20, 0, 0.8], np.pi)]
        return unit_history(*placements), jnp.ones(4), jnp.int32(8)  # (23) 0 1
    placements = [([0, 0, 0], yaw0), ([0, 0, 1.5], np.pi / 2), ([20, 0, 0], 0.0), (front, yaw0 + np.pi)]
    real = jnp.array([1.0, 1.0, 1.0, 0.0 if case == "filler" else 1.0])
    return unit_history(*placements), real, jnp.int32(5)  # (03) 1 2: 3 generated at `front`


@pytest.mark.parametrize("order", ["sequential", "parallel"])
def test_virtual_partners_and_fillers_are_no_guidance_targets(template_net, order):
    """With a stand-in model whose x0 is a fixed pair window, only guidance moves anyone. The
    probe (character 1) must not react to where a virtual partner or an imaginary filler
    stands, while it does react to a real partner standing on the same spot."""
    fn = clip_fn(_order(order))
    key = jax.random.PRNGKey(0)
    out = {}
    for case in ("virtual", "filler", "real"):
        for flip in (False, True):
            clip = fn(template_net, key, *_probe_scene(case, flip))
            assert_finite(clip)
            out[case, flip] = np.asarray(clip.windows[1, H:])
    np.testing.assert_allclose(out["virtual", False], out["virtual", True], atol=1e-6)
    np.testing.assert_allclose(out["filler", False], out["filler", True], atol=1e-6)
    moved = np.abs(world_hips(out["real", False]) - world_hips(out["real", True])).max()
    assert moved > 0.05, "control: a real character on that spot must push the probe"


# =========================================================================== guided unit clips


def _min_group_distance(windows, a=(0, 1), b=(2, 3)) -> float:
    """Closest approach of the two groups at the clip's last frame (seam blending keeps the first
    generated frames continuous with the observed overlap; guidance separates them by the end)."""
    hips = world_hips(windows[:, -1:])
    return float(min(np.linalg.norm(hips[i] - hips[j], axis=-1).min() for i in a for j in b))


@pytest.mark.parametrize("order", ["sequential", "parallel"])
def test_guidance_separates_overlapping_groups(net, order):
    a, b = ([0, 0, 0], 0.0), ([0, 0, 0.8], np.pi)
    history = unit_history(a, b, a, b)  # pair (2, 3) stands exactly on pair (0, 1)
    # No temporal smoothing of the hip step here: the random tiny model's hips scatter from frame
    # to frame, so their per-frame gradients point every way and averaging them cancels.
    guided_fn = clip_fn(_order(order, smooth=0.0))
    free_fn = clip_fn(_order(order, guidance=False, smooth=0.0))
    gains = []
    for seed in range(6):  # the random model scatters hips; a gradient step is no guarantee per key
        key = jax.random.PRNGKey(seed)
        guided = guided_fn(net, key, history, jnp.ones(4), jnp.int32(0))
        free = free_fn(net, key, history, jnp.ones(4), jnp.int32(0))
        assert_finite((guided, free))
        with_g, without = _min_group_distance(guided.windows), _min_group_distance(free.windows)
        assert with_g > without, (order, seed, with_g, without)
        gains.append(with_g - without)
    assert np.mean(gains) > 0.3, gains


def test_unit_clip_outputs_real_characters_only(net):
    fn = clip_fn(CFG)
    history = unit_history(([0, 0, 0], 0.0), ([0, 0, 0.8], np.pi), ([3, 0, 0], 0.5), ([3, 0, 0.8], 2.0))
    for action in (0, 3, 8, 9):
        clip = fn(net, jax.random.PRNGKey(action), history, jnp.ones(4), jnp.int32(action))
        assert_finite(clip)
        windows, slots = np.asarray(clip.windows), np.asarray(clip.slot_windows)
        assert windows.shape == (4, W, rep.FEATURE_DIM) and slots.shape == (G.MAX_GROUPS, 2, W, rep.FEATURE_DIM)
        for c in range(4):
            np.testing.assert_array_equal(windows[c], slots[G.SLOT_OF[action, c], G.SIDE_OF[action, c]])
        np.testing.assert_allclose(windows[:, :H], np.asarray(history), atol=2e-4)  # observed kept
        for s in range(G.MAX_GROUPS):
            if not G.SLOT_VALID[action, s]:
                assert not slots[s].any(), "an unused slot produced motion"
            elif G.REGROUPINGS[action, s, 1] == G.VIRTUAL:
                virtual = slots[s, 1]
                assert virtual.any() and not any(np.array_equal(virtual, w) for w in windows)


def test_unit_clip_is_deterministic(net):
    history = unit_history(([0, 0, 0], 0.0), ([0, 0, 0.8], np.pi), ([3, 0, 0], 0.5), ([3, 0, 0.8], 2.0))
    for order in ("sequential", "parallel"):
        fn = clip_fn(_order(order))
        one = fn(net, jax.random.PRNGKey(3), history, jnp.ones(4), jnp.int32(1))
        again = fn(net, jax.random.PRNGKey(3), history, jnp.ones(4), jnp.int32(1))
        other = fn(net, jax.random.PRNGKey(4), history, jnp.ones(4), jnp.int32(1))
        np.testing.assert_array_equal(one.windows, again.windows)
        assert np.abs(np.asarray(one.windows[:, H:]) - np.asarray(other.windows[:, H:])).max() > 1e-3


# --------------------------------------------------------------------------- the packed layout

# Four characters with no two at the social distance tau = 1 m (where J_hip's cap has a kink, a
# float's difference could flip the gradient).
PACK_PLACES = (([0, 0, 0], 0.0), ([0.7, 0, 0.1], 3.0), ([0.2, 0, 1.3], 1.0), ([1.1, 0, 0.9], 2.0))


@functools.lru_cache(maxsize=None)
def units_fn(config: S.SpaceConfig):
    """Jitted ``(net, keys, history, real, actions, external) -> UnitClip`` over a unit axis."""
    return jax.jit(lambda n, k, h, r, a, e: S.units_clip(n, k, h, r, a, e, config))


def _units_inputs(u: int):
    history = jnp.stack([unit_history(*PACK_PLACES) + jnp.float32(0.3 * i) * jnp.asarray(
        np.eye(rep.FEATURE_DIM, dtype=np.float32)[0]) for i in range(u)])  # units differ (a position feature)
    external = GD.Targets(jnp.full((u, 2, W, 2), 0.4), jnp.ones((u, 2)))
    return jax.random.split(jax.random.PRNGKey(5), u), history, jnp.ones((u, 4)), external


@pytest.mark.parametrize("blend", [0, NEW], ids=["no-blend", "blend"])
def test_packed_layout_equals_all_slots_where_no_chunk_holds_two_groups_of_a_unit(net, blend):
    """Only real groups generated, the same clips: one unit for every action, and three units
    whose groups never share a chunk (at most three groups each, or four in every unit)."""
    cfg = dataclasses.replace(CFG, seam_blend=blend)
    slots_fn = units_fn(dataclasses.replace(cfg, layout="slots"))
    packed_fn = units_fn(dataclasses.replace(cfg, layout="packed"))
    cases = [(1, (a,)) for a in range(G.NUM_ACTIONS)] + [(3, (0, 1, 2)), (3, (3, 5, 8)), (3, (9, 9, 9)), (3, (2, 8, 0))]
    for u, actions in cases:
        keys, history, real, external = _units_inputs(u)
        a = jnp.asarray(actions, jnp.int32)
        want = slots_fn(net, keys, history, real, a, external)
        got = packed_fn(net, keys, history, real, a, external)
        assert_finite(got)
        np.testing.assert_allclose(got.slot_windows, want.slot_windows, atol=5e-4, err_msg=str(actions))
        np.testing.assert_allclose(got.raw_windows, want.raw_windows, atol=5e-4, err_msg=str(actions))


def test_packed_layout_couples_only_a_unit_whose_3rd_and_4th_groups_share_a_chunk(net):
    # Units 0 and 1 have four groups, unit 2 two. Chunks of U = 3 groups by (k, unit): the first
    # groups, the second groups, then units 0 and 1's third groups with unit 0's fourth, then
    # unit 1's fourth alone.
    keys, history, real, external = _units_inputs(3)
    a = jnp.asarray([9, 9, 0], jnp.int32)
    cfg = dataclasses.replace(CFG, seam_blend=0)
    want = units_fn(dataclasses.replace(cfg, layout="slots"))(net, keys, history, real, a, external)
    got = units_fn(dataclasses.replace(cfg, layout="packed"))(net, keys, history, real, a, external)
    diff = np.abs(np.asarray(got.slot_windows) - np.asarray(want.slot_windows)).max(axis=(2, 3, 4))  # [U, S]
    np.testing.assert_allclose(diff[1:], 0.0, atol=5e-4)  # unit 1 (chunks 1-4 alone) and unit 2
    np.testing.assert_allclose(diff[0, :2], 0.0, atol=5e-4)  # unit 0's first two groups
    assert diff[0, 2:].max() > 1e-3  # its 3rd and 4th guided against each other's estimates


def test_packed_layout_runs_the_network_only_on_real_groups():
    """Network calls of a clip: one per DDIM step and chunk of U groups, ceil(groups / U) chunks."""
    calls = []

    def counting_apply(params, x, t, c):
        jax.debug.callback(lambda b: calls.append(int(b)), x.shape[0])
        return jnp.broadcast_to(params, x.shape)

    counted = make_net(counting_apply, jnp.asarray(canonical_pair()), STATS01, 0, 1)
    fn = units_fn(dataclasses.replace(CFG, layout="packed"))
    for actions, groups in (((0, 0, 0), 6), ((3, 0, 0), 7), ((9, 9, 9), 12), ((9, 3, 1), 9)):
        keys, history, real, external = _units_inputs(3)
        calls.clear()
        jax.block_until_ready(fn(counted, keys, history, real, jnp.asarray(actions, jnp.int32), external))
        chunks = -(-groups // 3)
        assert calls == [3] * (chunks * CFG.sampler.num_steps), (actions, calls)


# =========================================================================== the environment

SIGMA2 = 1e8  # the random tiny model's seam jerk D is ~1e7-1e8 (m/s^2)^2; keeps r_smooth well above 0


@pytest.fixture(scope="module")
def env_setup(net):
    env = E.InteractionEnv(E.EnvConfig(space=CFG, episode_clips=2, novelty_window=3, pair_distance=2.0,
                                       **E.PAPER_REWARD))
    bank = jnp.asarray(np.stack([canonical_pair(), canonical_pair(speed=0.03)]))
    params = E.EnvParams(net=net, bank=bank, smooth_sigma2=jnp.float32(SIGMA2))
    return env, params, jax.jit(env.reset), jax.jit(env.step)


def test_env_vmapped_step_equals_unbatched(env_setup):
    env, params, reset, step = env_setup
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    states = [reset(k, params)[1] for k in keys]
    batch = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *states)
    actions = jnp.array([0, 4, 9])
    step_keys = jax.random.split(jax.random.PRNGKey(1), 3)
    vstep = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    batched = vstep(step_keys, batch, actions, params)
    assert_finite(batched)
    # 1e-3 (a millimetre on positions): the random tiny model amplifies the rounding of the
    # batched matmuls (with XLA's optimisation passes off, an Ice Lake Xeon gave 2.7e-4 m on
    # one hip); a vmap that mixed up the scenes would be off by the distance between them, metres.
    for i in range(3):
        single = step(step_keys[i], states[i], actions[i], params)
        jax.tree_util.tree_map(lambda b, s: np.testing.assert_allclose(b[i], s, rtol=1e-3, atol=1e-3), batched, single)


def test_env_rewards_and_auto_reset(env_setup):
    env, params, reset, step = env_setup
    obs, state = reset(jax.random.PRNGKey(2), params)
    assert_finite((obs, state))
    assert obs.pelvis.shape == (4, 2) and obs.poses.shape == (4, 66 * len(E.OBS_POSE_FRAMES)) and int(state.t) == 0
    np.testing.assert_array_equal(state.recent, [0, -1, -1])
    _, _, r_same, _, info_same = step(jax.random.PRNGKey(3), state, jnp.int32(0), params)
    assert float(info_same["r_div"]) == 0.0, "the initial grouping is not new"
    obs1, state1, r1, done1, info1 = step(jax.random.PRNGKey(3), state, jnp.int32(1), params)
    assert_finite((obs1, state1, r1, info1))
    assert float(info1["r_div"]) == 1.0 and not bool(done1) and int(state1.t) == 1
    for info, r in ((info_same, r_same), (info1, r1)):
        assert 0.0 < float(info["r_smooth"]) <= 1.0
        np.testing.assert_allclose(info["r_smooth"], np.exp(-float(info["seam_jerk"]) / SIGMA2), rtol=1e-5)
        np.testing.assert_allclose(r, info["r_smooth"] + info["r_div"], rtol=1e-6)
    np.testing.assert_array_equal(state1.recent, [1, 0, -1])
    assert int(info1["transitions"]) == 4
    # Same key, same result; another key, another clip.
    again = step(jax.random.PRNGKey(3), state, jnp.int32(1), params)
    np.testing.assert_array_equal(again[1].window, state1.window)
    other = step(jax.random.PRNGKey(4), state, jnp.int32(1), params)
    assert np.abs(np.asarray(other[1].window[:, H:]) - np.asarray(state1.window[:, H:])).max() > 1e-3
    # The episode ends after episode_clips = 2 steps and starts over.
    obs2, state2, r2, done2, info2 = step(jax.random.PRNGKey(5), state1, jnp.int32(0), params)
    assert bool(done2) and int(state2.t) == 0 and float(state2.episode_return) == 0.0
    np.testing.assert_array_equal(state2.recent, [0, -1, -1])
    assert float(info2["r_div"]) == 0.0  # 0 was used within the window
    np.testing.assert_allclose(info2["episode_return"], r1 + r2, rtol=1e-6)
    assert_finite((obs2, state2))


def test_seam_jerk_energy_hand_made():
    f = jnp.arange(20, dtype=jnp.float32)[:, None, None]
    still_acc = jnp.broadcast_to(0.01 * f**2, (20, NUM_JOINTS, 3))  # constant acceleration: no jerk
    np.testing.assert_allclose(E.seam_jerk_energy(still_acc, 10), 0.0, atol=1e-3)
    cubic = jnp.zeros((20, NUM_JOINTS, 3)).at[..., 0].set(jnp.broadcast_to(1e-3 * f[:, 0] ** 3, (20, NUM_JOINTS)))
    # Third difference 6e-3 per frame^3 -> acc changes by 6e-3 * fps^2 per frame, x only.
    np.testing.assert_allclose(E.seam_jerk_energy(cubic, 10), (6e-3 * float(FPS) ** 2) ** 2, rtol=1e-2)
    windows = np.asarray(rep.motion_to_features(jnp.stack([cubic, cubic]), None))[None]  # [1, 2, 19, 262]
    assert E.data_seam_sigma2(windows, 8) == pytest.approx((6e-3 * float(FPS) ** 2) ** 2, rel=1e-2)
    # The reward on that seam: r_smooth = exp(-D / sigma^2), plus lambda_div for a new grouping.
    four = jnp.asarray(np.asarray(rep.motion_to_features(jnp.stack([cubic] * 4), None)))  # [4, 19, 262]
    d = (6e-3 * float(FPS) ** 2) ** 2
    recent = jnp.asarray([0, -1, -1])
    for weight in (1.0, 0.2):
        r_new, parts = E.reward(four, 10, recent, jnp.int32(4), jnp.float32(d), weight)
        r_old, _ = E.reward(four, 10, recent, jnp.int32(0), jnp.float32(d), weight)
        assert float(parts["r_smooth"]) == pytest.approx(np.exp(-1.0), rel=3e-2)
        assert float(r_new - r_old) == pytest.approx(weight, abs=1e-6)  # only r_div differs
    with pytest.raises(ValueError, match="div_weight"):
        E.EnvConfig(div_weight=-1.0)
    with pytest.raises(ValueError, match="met_penalty_m"):
        E.EnvConfig(met_penalty_m=-1.0)


def test_tenure_earns_r_div_hand_made():
    """div_tenure T: a change earns r_div times the share of real members that had been in their
    grouping at least T clips; T = 1 is eq. 15 as written (the whole bonus at every change)."""
    memory = jnp.asarray([[3, 3, 3], [3, 3, 1], [2, 1, 2], [-1, -1, SC.NO_MEMORY]])  # newest first
    np.testing.assert_array_equal(jax.jit(E.tenure)(memory), [3, 2, 1, 2])
    np.testing.assert_array_equal(E.tenure(E.recent_mates(jnp.asarray([4, 4, 0]))), [2, 2, 2, 2])
    np.testing.assert_array_equal(E.tenure(E.recent_mates(jnp.asarray([0, -1, -1]))), [1, 1, 1, 1])
    share = jax.jit(E.tenure_share, static_argnums=1)
    assert float(share(E.tenure(memory), 2, None)) == pytest.approx(3 / 4)
    assert float(share(E.tenure(memory), 3, None)) == pytest.approx(1 / 4)
    assert float(share(E.tenure(memory), 2, jnp.array([0.0, 0.0, 1.0, 0.0]))) == 0.0
    assert float(share(E.tenure(memory), 2, jnp.array([1.0, 0.0, 1.0, 0.0]))) == pytest.approx(0.5)
    assert float(share(E.tenure(memory), 1, None)) == 1.0
    # The reward: a novel change pays lambda_div x the share, a keep nothing.
    f = jnp.arange(20, dtype=jnp.float32)[:, None, None]
    four = jnp.asarray(np.asarray(rep.motion_to_features(jnp.broadcast_to(0.01 * f**2, (4, 20, NUM_JOINTS, 3)), None)))
    recent = jnp.asarray([0, -1, -1])
    r_new, parts = E.reward(four, 10, recent, jnp.int32(4), jnp.float32(1.0), 0.8, earned=jnp.float32(0.5))
    r_keep, _ = E.reward(four, 10, recent, jnp.int32(0), jnp.float32(1.0), 0.8, earned=jnp.float32(0.5))
    assert float(parts["r_div"]) == pytest.approx(0.5) and float(r_new - r_keep) == pytest.approx(0.4, abs=1e-6)
    for bad in (0, 4):
        with pytest.raises(ValueError, match="div_tenure"):
            E.EnvConfig(div_tenure=bad)  # the novelty window (3) holds at most 3 clips of tenure


def _action_with(partner) -> int:
    """The re-grouping whose partner table (local, -1 alone) is ``partner``."""
    return int(np.nonzero((G.PARTNER == np.asarray(partner)[None]).all(axis=1))[0][0])


def test_partner_novelty_hand_made():
    """r_div's "partners" novelty: someone gets a real partner it met in none of its memory entries."""
    members = jnp.arange(4)
    memory = E.recent_mates(jnp.asarray([0, -1, -1]))  # only the grouping (0,1), (2,3) so far
    np.testing.assert_array_equal(memory[:, 0], G.PARTNER[0])
    assert (np.asarray(memory[:, 1:]) == SC.NO_MEMORY).all()
    novel = jax.jit(E.new_partner)
    keep, singles = _action_with([1, 0, 3, 2]), _action_with([-1, -1, -1, -1])
    old_pair, new_pair = _action_with([1, 0, -1, -1]), _action_with([2, -1, 0, -1])
    swap = _action_with([2, 3, 0, 1])
    assert not bool(novel(members, memory, keep, None))
    assert not bool(novel(members, memory, singles, None)), "dancing alone is never novel"
    assert not bool(novel(members, memory, old_pair, None))
    assert bool(novel(members, memory, new_pair, None)) and bool(novel(members, memory, swap, None))
    # A partner that is not real (a scene's filler) is no partner.
    assert not bool(novel(members, memory, new_pair, jnp.array([1.0, 1.0, 0.0, 1.0])))
    # Scene identities: members are slots, memory holds slots.
    slots = jnp.array([8, 3, 5, 12])
    scene_memory = jnp.array([[3, 5], [8, -1], [12, 8], [5, SC.NO_MEMORY]])  # 0 met 1 and 2, 2 met 3 and 0
    assert not bool(novel(slots, scene_memory, new_pair, None))  # (8, 5) met one clip ago
    assert bool(novel(slots, scene_memory, _action_with([3, -1, -1, 0]), None))  # (8, 12) never met
    met = np.asarray(E.met_matrix(slots, scene_memory))
    np.testing.assert_array_equal(met, [[0, 1, 1, 0], [1, 0, 0, 0], [1, 0, 0, 1], [0, 0, 1, 0]])
    # The reward takes the novelty it is given.
    four = jnp.zeros((4, 19, rep.FEATURE_DIM))
    r_novel, parts = E.reward(four, 10, jnp.asarray([0, -1, -1]), jnp.int32(singles), jnp.float32(1.0), 0.5,
                              novel=jnp.bool_(False))
    assert float(parts["r_div"]) == 0.0 and float(r_novel) == pytest.approx(float(parts["r_smooth"]))
    with pytest.raises(ValueError, match="novelty"):
        E.EnvConfig(novelty="episode")


# =========================================================================== scenes


def test_form_units_greedy_hand_made():
    # Two clusters; slot 7 imaginary. Greedy: first unplaced real character + its 3 nearest.
    form = jax.jit(SC.form_units)
    hips = np.array([[0, 0], [10, 0], [10.5, 0], [0.3, 0], [11, 0], [0.1, 0], [5, 0], [0, 0]], np.float32)
    real = np.array([1, 1, 1, 1, 1, 1, 1, 0])
    np.testing.assert_array_equal(form(hips, real, -np.ones(8, np.int32)), [[0, 5, 3, 6], [1, 2, 4, 7]])
    real = np.array([1, 0, 0, 1, 1, 1, 0, 0, 0, 0, 0, 0])
    hips12 = np.zeros((12, 2), np.float32)
    hips12[[0, 3, 4, 5], 0] = [0, 1, 9, 2]
    np.testing.assert_array_equal(form(hips12, real, -np.ones(12, np.int32)),
                                  [[0, 3, 5, 4], [1, 2, 6, 7], [8, 9, 10, 11]])
    # With 0 and 4 partners the pair is one atom (centre x 4.5): 5 (x 2) is then nearer than 3 (x 1).
    partner = -np.ones(12, np.int32)
    partner[[0, 4]] = [4, 0]
    np.testing.assert_array_equal(form(hips12, real, partner), [[0, 4, 5, 3], [1, 2, 6, 7], [8, 9, 10, 11]])
    with pytest.raises(ValueError, match="multiple of 4"):
        SC.form_units(jnp.zeros((6, 2)), jnp.ones(6), -jnp.ones(6, jnp.int32))


@variants
def test_unit_actions_apply_actions_round_trip(variant):
    rng = np.random.default_rng(0)
    for _ in range(5):
        units = jnp.asarray(rng.permutation(12).reshape(3, 4).astype(np.int32))
        actions = jnp.asarray(rng.integers(0, 10, 3).astype(np.int32))
        partner = variant(SC.apply_actions)(jnp.full(12, -1, jnp.int32), units, actions)
        p = np.asarray(partner)
        assert all(p[p[i]] == i for i in range(12) if p[i] >= 0), "partners are mutual"
        np.testing.assert_array_equal(variant(SC.unit_actions)(partner, units), actions)
    # A partner outside the unit counts as none.
    units = jnp.arange(8, dtype=jnp.int32).reshape(2, 4)
    partner = jnp.array([4, 2, 1, -1, 0, -1, -1, -1], jnp.int32)
    np.testing.assert_array_equal(variant(SC.unit_actions)(partner, units), [G.action_of_partner([-1, 2, 1, -1]), 9])


def test_scene_not_multiple_of_four_and_adding_characters(net):
    scene, first = start_fn()(net, jax.random.PRNGKey(0), 6, CFG, capacity=8, facing="centre")
    real = np.asarray(scene.real)
    np.testing.assert_array_equal(real, [1] * 6 + [0] * 2)
    assert first.positions.shape == (1, 8, NEW, NUM_JOINTS, 3)
    assert_finite((scene, first))

    def check_partners(partner, real):
        """Only real characters have partners, and partners are mutual."""
        for row in np.asarray(partner).reshape(-1, 8):
            for i in np.nonzero(row >= 0)[0]:
                assert real[i] and real[row[i]] and row[row[i]] == i, row

    check_partners(first.partner, real)
    scene2, clips = rollout_fn()(net, jax.random.PRNGKey(1), scene)
    assert_finite((scene2, clips))
    check_partners(clips.partner, real)
    # Real characters continue their own history (observed frames inpainted in the world).
    np.testing.assert_allclose(scene2.window[:6, :H], scene.window[:6, -H:], atol=2e-4)
    # Metrics over the scene see only the six real characters.
    positions = np.asarray(clips.positions[0])
    assert float(sm.hip_distance(jnp.asarray(positions), scene2.real)) == pytest.approx(
        float(sm.hip_distance(jnp.asarray(positions[:6]), jnp.ones(6))), rel=1e-6)

    recorded = np.asarray(clips.positions).copy()
    template = jnp.asarray(canonical_pair())[None]
    scene3 = SC.add_characters(scene2, 2, template, np.array([0.3]), np.array([[15.0, 0.0, 0.0]]))
    np.testing.assert_array_equal(scene3.window[:6], scene2.window[:6])
    np.testing.assert_array_equal(scene3.partner[:6], scene2.partner[:6])
    np.testing.assert_array_equal(scene3.real, np.ones(8))
    np.testing.assert_array_equal(scene3.observed, [1] * 6 + [0] * 2)
    assert sorted(np.asarray(scene3.units).reshape(-1).tolist()) == list(range(8))
    assert 7 in [u for u in np.asarray(scene3.units).tolist() if 6 in u][0], "the newcomers share a unit"
    np.testing.assert_allclose(world_hips(scene3.window[6, :1])[0], [15.0, 0.0], atol=1e-5)
    scene4, clips2 = rollout_fn()(net, jax.random.PRNGKey(2), scene3)
    assert_finite((scene4, clips2))
    np.testing.assert_array_equal(np.asarray(clips.positions), recorded)
    np.testing.assert_allclose(scene4.window[:6, :H], scene3.window[:6, -H:], atol=2e-4)
    assert int(clips2.partner[0, 6]) == 7 and int(clips2.partner[0, 7]) == 6, "newcomers' first clip: together"
    check_partners(clips2.partner, np.ones(8))
    np.testing.assert_array_equal(scene4.observed, np.ones(8))


def test_first_clip_has_no_phantom_targets(net):
    """In a scene's first clip nobody has moved yet, so a unit has no other-unit targets: unit 0
    (its pair 0 at the world origin) must come out the same whether unit 1 (20 m away) holds
    four characters or four fillers."""
    yaw = np.zeros(4, np.float32)
    origin = np.array([[0, 0, 0], [3, 0, 0], [20, 0, 0], [23, 0, 0]], np.float32)
    frames = SC.first_clip_frames(yaw, origin)
    key, actions = jax.random.PRNGKey(0), jnp.zeros(2, jnp.int32)
    full, _ = SC.empty_scene(8, CFG)
    half, _ = SC.empty_scene(4, CFG, capacity=8)
    _, new_full, _ = first_clip_fn()(net, key, full, actions, frames)
    _, new_half, _ = first_clip_fn()(net, key, half, actions, frames)
    assert_finite((new_full, new_half))
    np.testing.assert_allclose(new_full[:4], new_half[:4], atol=1e-5)


# =========================================================================== generate: bad arguments


@pytest.fixture(scope="module")
def generate_failures(tmp_path_factory):
    """Run the bad command lines at once (each pays the interpreter and JAX start-up)."""
    tmp = tmp_path_factory.mktemp("generate")
    garbage = tmp / "garbage.msgpack"
    garbage.write_bytes(b"this is not a checkpoint")
    not_planner = checkpoint.save(tmp / "model.msgpack", {"w": np.zeros(2, np.float32)}, {"kind": "diffusion"})
    cases = {
        "one_character": (["--characters", "1"], "characters"),
        "no_clips": (["--clips", "0"], "clips"),
        "missing_planner": (["--planner", str(tmp / "nothing_here")], "planner"),
        "garbage_planner": (["--planner", str(garbage)], "checkpoint"),
        "not_a_planner": (["--planner", str(not_planner)], "not a planner"),
    }
    procs = {}
    for name, (args, _) in cases.items():
        # A missing model: an argument error must come before the model is loaded.
        cmd = [sys.executable, "-m", "experiments.generate", "--model", str(tmp / "no_model.msgpack"),
               "--out", str(tmp / name), *args]
        procs[name] = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    results = {}
    for name, proc in procs.items():
        out, err = proc.communicate(timeout=180)
        results[name] = (proc.returncode, out, err, cases[name][1], tmp / name)
    return results


@pytest.mark.parametrize("case", ["one_character", "no_clips", "missing_planner", "garbage_planner", "not_a_planner"])
def test_generate_rejects_bad_arguments(generate_failures, case):
    rc, out, err, expected, out_dir = generate_failures[case]
    lines = err.strip().splitlines()
    assert rc != 0, (out, err)
    assert len(lines) == 1 and lines[0].startswith("error:"), err
    assert expected in lines[0] and "no_model" not in lines[0], lines[0]
    assert not out_dir.exists(), "nothing may be written for bad arguments"


def test_generate_writes_real_characters_only(tmp_path, capsys):
    """Three characters (capacity 4): the filler and the virtual partner reach no output file."""
    import json

    from experiments import generate
    from mcia.diffusion import pretrained

    config = dataclasses.replace(TINY, max_frames=40)  # generate's windows: 10 observed + 30 new
    model_path = pretrained.save_model_file(
        tmp_path / "tiny.msgpack", pretrained.make_model(config, random_params(config), STATS01, ("salsa",)))
    out = tmp_path / "scene"
    generate.main(["--characters", "3", "--clips", "1", "--ddim-steps", "1", "--first-clip-steps", "0", "--model", str(model_path),
                   "--out", str(out)])
    metrics = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert metrics["characters"] == 3 and metrics["frames"] == 30
    with np.load(out / "scene.npz") as z:
        assert z["positions"].shape == (3, 30, NUM_JOINTS, 3) and np.all(np.isfinite(z["positions"]))
        np.testing.assert_array_equal(z["partner"], [[1, 0, -1]])  # 2's partner slot is a filler
    assert sorted(p.name for p in out.glob("*.bvh")) == [f"character_{i:03d}.bvh" for i in range(3)]


def test_smoothed_rigid_step_is_an_ascent_direction_and_spares_observed_frames():
    g = jax.random.normal(jax.random.PRNGKey(0), (2, W, rep.FEATURE_DIM))
    stats = rep.NormStats(jnp.zeros(rep.FEATURE_DIM), jnp.ones(rep.FEATURE_DIM) * 0.5)
    for sigma in (0.0, 2.0, 4.0):
        step = GD.rigid_precondition(g, stats, sigma, smooth_start=H)
        assert float(jnp.sum(step * g)) > 0.0  # still ascends J
    smooth = np.asarray(GD.temporal_smoothing(W, 3.0, H))
    np.testing.assert_allclose(smooth[:H], np.eye(W)[:H])  # observed frames untouched
    np.testing.assert_allclose(smooth.sum(axis=1), 1.0, rtol=1e-6)
    assert np.all(np.linalg.eigvalsh(0.5 * (smooth[H:, H:] + smooth[H:, H:].T)) > -1e-6)


def test_first_clip_steps_samples_only_the_first_clip_at_its_count(net):
    """``first_clip_steps``: a scene's first clip (and the environment's bank) is drawn as with that
    many DDIM steps; the clips after it keep the sampler's."""
    import dataclasses

    plain = dataclasses.replace(CFG, first_clip_steps=0)  # 0: the sampler's own count
    more = dataclasses.replace(CFG, first_clip_steps=5)
    as_five = dataclasses.replace(plain, sampler=dataclasses.replace(CFG.sampler, num_steps=5))
    key = jax.random.PRNGKey(3)
    _, first_more = start_fn()(net, key, 8, more)
    _, first_five = start_fn()(net, key, 8, as_five)
    _, first_plain = start_fn()(net, key, 8, plain)
    np.testing.assert_allclose(first_more.positions, first_five.positions, atol=1e-5)
    assert not np.allclose(first_more.positions, first_plain.positions, atol=1e-3)  # the count mattered
    assert more.first_clip_sampler.num_steps == 5 and plain.first_clip_sampler is plain.sampler
    assert more.sampler == plain.sampler  # later clips: the sampler's own steps
    assert (more.steps_label, plain.steps_label) == ("2 DPM-Solver++(2M) steps (a scene's first clip 5)",
                                                     "2 DPM-Solver++(2M) steps")
    from mcia.interaction import env as E
    bank_more = E.generate_bank(net, key, 2, more)
    np.testing.assert_allclose(bank_more, E.generate_bank(net, key, 2, as_five), atol=1e-5)
    with pytest.raises(ValueError, match="first_clip_steps must be >= 0"):
        dataclasses.replace(CFG, first_clip_steps=-1)
