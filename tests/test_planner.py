"""The transition planner: permutation equivariance of the policy, GAE, the PPO loss
pieces, a tiny end-to-end ``train``, chunking and checkpoint resume, and ``experiments.ppo``
end to end on a tiny model file.

Everything model-driven runs a tiny denoiser (width 32, one block) with random parameters.
The in-process environment uses windows of H = 4 observed + w = 6 new frames and 2 DDIM
steps; ``experiments.ppo`` uses its own 40-frame windows (its SpaceConfig is not a flag) with
1 DDIM step. Compilation dominates the cost, so each compiled function is built once in a
module fixture and shared.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import shutil

import distrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from denoiser_helpers import random_denoiser_params
from mcia import checkpoint
from mcia import representation as rep
from mcia.data.skeleton import LEFT_HIP, LEFT_SHOULDER, NUM_JOINTS, RIGHT_HIP, RIGHT_SHOULDER
from mcia.diffusion import pretrained
from mcia.diffusion.denoiser import DenoiserConfig, InteractionDenoiser
from mcia.diffusion.net import make_net
from mcia.diffusion.sampler import SamplerConfig
from mcia.interaction import env as E
from mcia.interaction import groups as G
from mcia.interaction import scene as SC
from mcia.interaction import space as S
from mcia.planner import load_planner, load_policy, network as N, planner_action_set, ppo, scene_observations

H, NEW = 4, 6
W = H + NEW
CFG = S.SpaceConfig(observed=H, new=NEW, first_clip_steps=0, sampler=SamplerConfig(num_steps=2))
# max_frames 40 so that the same parameters also serve experiments.ppo's 10 + 30 frame windows.
TINY = DenoiserConfig(width=32, blocks=1, heads=2, ffn=64, max_frames=40, num_motion_types=1, dropout=0.0)
STATS01 = rep.NormStats(np.zeros(rep.FEATURE_DIM, np.float32), np.ones(rep.FEATURE_DIM, np.float32))
PPO = ppo.PPOConfig(num_envs=2, rollout_steps=2, num_updates=2, update_epochs=1, num_minibatches=1, hidden=16,
                    layers=1)
SIGMA2 = 1e8  # the random tiny model's seam jerk D is ~1e7-1e8 (m/s^2)^2; keeps r_smooth off 0
KEY = jax.random.PRNGKey(0)

variants = pytest.mark.parametrize("variant", [lambda f: f, jax.jit], ids=["eager", "jit"])


def assert_finite(tree):
    for leaf in jax.tree_util.tree_leaves(tree):
        assert np.all(np.isfinite(np.asarray(leaf))), "NaN or inf in an output"


def _leaves(a, b):
    """Paired leaves of two pytrees of the same layout. Their static parts may differ (a
    TrainState's ``tx`` is a new closure in every trace), so leaves are compared, not trees."""
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(la) == len(lb)
    return zip(la, lb)


def assert_trees_close(a, b, rtol=1e-5, atol=1e-6):
    for x, y in _leaves(a, b):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol)


def assert_trees_equal(a, b):
    for x, y in _leaves(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


# --------------------------------------------------------------------------- synthetic motion


def _body() -> np.ndarray:
    """A standing skeleton ``[22, 3]`` at the origin facing +Z (left side at +X)."""
    body = np.zeros((NUM_JOINTS, 3), np.float32)
    body[:, 1] = np.linspace(0.9, 1.6, NUM_JOINTS)
    body[:, 0] = np.linspace(-0.05, 0.05, NUM_JOINTS)
    body[LEFT_HIP, 0], body[RIGHT_HIP, 0] = 0.1, -0.1
    body[LEFT_SHOULDER, 0], body[RIGHT_SHOULDER, 0] = 0.18, -0.18
    return body


def character(origin, yaw: float, frames: int, drift=(0.0, 0.0, 0.0), sway: float = 0.0) -> np.ndarray:
    """World features ``[frames, 262]`` of the body at ``origin`` facing ``yaw``, drifting and
    swaying sideways (so accelerations are not all zero)."""
    t = np.arange(frames + 1, dtype=np.float32)
    body = np.asarray(rep.rotate_y(jnp.asarray(_body()), jnp.float32(yaw)))
    offsets = t[:, None] * np.asarray(drift, np.float32)[None] + np.outer(sway * np.sin(0.7 * t), [1.0, 0.0, 0.0])
    positions = body[None] + (np.asarray(origin, np.float32) + offsets)[:, None, :]
    return np.asarray(rep.motion_to_features(jnp.asarray(positions, jnp.float32), None))


def canonical_pair(frames: int, speed: float = 0.01, sway: float = 0.0, turn: float = 0.5) -> np.ndarray:
    """A canonical two-person window ``[2, frames, 262]``: A at the origin facing +Z, B 0.8 m in
    front facing A, turned ``turn`` radians away (exactly face to face, the summed facing the
    unit frame takes its heading from vanishes and that heading is float noise)."""
    a = character([0.0, 0.0, 0.0], 0.0, frames, drift=(0.0, 0.0, speed), sway=sway)
    b = character([0.0, 0.0, 0.8], np.pi - turn, frames, drift=(speed, 0.0, 0.0), sway=sway)
    return np.stack([a, b])


def random_params(config: DenoiserConfig, seed: int = 0):
    return random_denoiser_params(config, W, seed)


_MODULE = InteractionDenoiser(TINY)


def tiny_apply(params, x, t, c):
    return _MODULE.apply(params, x, t, c, deterministic=True)


# --------------------------------------------------------------------------- shared compiled pieces


@pytest.fixture(scope="module")
def denoiser_params():
    return random_params(TINY)


@pytest.fixture(scope="module")
def env_setup(denoiser_params):
    net = make_net(tiny_apply, denoiser_params, STATS01, motion_type=0, null_type=TINY.null_motion_type)
    env = E.InteractionEnv(E.EnvConfig(space=CFG, episode_clips=2, novelty_window=3, pair_distance=2.0,
                                       **E.PAPER_REWARD))
    bank = jnp.asarray(np.stack([canonical_pair(W), canonical_pair(W, speed=0.03, sway=0.02)]))
    params = E.EnvParams(net=net, bank=bank, smooth_sigma2=jnp.float32(SIGMA2))
    return env, params, jax.jit(env.reset), jax.jit(env.step)


def _facing_sum(state: E.EnvState) -> float:
    """|sum of the characters' facing directions| at the last frame: what the unit frame's
    heading is taken from."""
    facing = rep.facing_direction(rep.features_to_positions(state.window[:, -1]))
    return float(jnp.linalg.norm(facing.sum(axis=0)))


@pytest.fixture(scope="module")
def real_states(env_setup):
    """A reset state and the state after a one-pair re-grouping (partners and singles, and two
    entries in the novelty window), with their observations."""
    env, params, reset, step = env_setup
    for seed in range(2, 20):  # a placement whose unit frame is well conditioned (see canonical_pair)
        obs0, state0 = reset(jax.random.PRNGKey(seed), params)
        if _facing_sum(state0) > 0.3:
            break
    obs1, state1, *_ = step(jax.random.PRNGKey(3), state0, jnp.int32(5), params)
    assert int(state1.action) == 5 and np.asarray(state1.recent).tolist() == [5, 0, -1]
    return [(obs0, state0), (obs1, state1)]


PLANNER = N.PlannerConfig(hidden=16, layers=2)


def synthetic_observation(seed: int) -> E.Observation:
    rng = np.random.default_rng(seed)
    action = int(rng.integers(G.NUM_ACTIONS))
    p = G.PARTNER[action]
    partner = (p[:, None] == np.arange(4)[None]).astype(np.float32)
    per = lambda d: jnp.asarray(rng.normal(0.0, 1.0, (4, d)), jnp.float32)  # noqa: E731
    return E.Observation(per(2), per(2), per(2), per(66 * len(E.OBS_POSE_FRAMES)),
                         jnp.asarray(partner), jnp.asarray(rng.integers(0, 3, G.NUM_ACTIONS), jnp.float32),
                         jnp.float32(rng.uniform()), jnp.asarray(np.maximum(partner, rng.integers(0, 2, (4, 4))),
                                                                 jnp.float32),
                         G.allowed_actions("all"))


@pytest.fixture(scope="module")
def planner_setup():
    """A planner with random parameters everywhere (its own init scales the block scores by
    0.01 and the novelty weight by 0, which would make every logit nearly equal) and one
    compiled ``(obs) -> logits, probs, value`` for the original and all 24 relabellings."""
    network = N.Planner(PLANNER)
    shapes = jax.eval_shape(network.init, KEY, synthetic_observation(0))
    rng = np.random.default_rng(1)
    params = jax.tree_util.tree_map(lambda s: jnp.asarray(rng.normal(0.0, 0.5, s.shape), jnp.float32), shapes)

    def heads(obs):
        pi, value = network.apply(params, obs)
        return pi.logits, pi.probs, value

    @jax.jit
    def original_and_permuted(obs):
        permuted = jax.vmap(lambda perm, index: heads(N.permute_observation(obs, perm, index)))(
            jnp.asarray(G.PERMUTATIONS), jnp.arange(len(G.PERMUTATIONS)))
        return heads(obs), permuted

    return network, params, original_and_permuted


# =========================================================================== permutation equivariance


def test_policy_is_permutation_equivariant(planner_setup, real_states):
    """Direction convention: ``permute_observation(obs, perm, p)`` relabels old character ``c``
    as new character ``perm[c]``, and ``PERMUTED_ACTION[p, a]`` is the re-grouping that action
    ``a`` becomes under that relabelling. So the new policy must give action
    ``PERMUTED_ACTION[p, a]`` what the old one gave ``a``: ``new[PERMUTED_ACTION[p]] == old``.
    The value is invariant."""
    _, _, original_and_permuted = planner_setup
    observations = [obs for obs, _ in real_states] + [synthetic_observation(s) for s in (1, 2, 3)]
    wrong_direction_fails = False
    for obs in observations:
        (logits, probs, value), (p_logits, p_probs, p_value) = original_and_permuted(obs)
        assert_finite((logits, probs, value, p_logits, p_probs, p_value))
        assert p_logits.shape == (24, G.NUM_ACTIONS) and p_value.shape == (24,)
        assert np.ptp(np.asarray(probs)) > 1e-3, "all actions equally likely: the test would be vacuous"
        pa = G.PERMUTED_ACTION
        np.testing.assert_allclose(np.take_along_axis(np.asarray(p_logits), pa, axis=1),
                                   np.broadcast_to(logits, (24, G.NUM_ACTIONS)), rtol=1e-4, atol=1e-4)
        np.testing.assert_allclose(np.take_along_axis(np.asarray(p_probs), pa, axis=1),
                                   np.broadcast_to(probs, (24, G.NUM_ACTIONS)), rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(p_value, np.full(24, float(value)), rtol=1e-4, atol=1e-4)
        # The opposite reading (new == old[PERMUTED_ACTION[p]]) differs for permutations whose
        # action map is not an involution, so the check above pins the direction.
        wrong = np.asarray(logits)[pa]
        wrong_direction_fails |= not np.allclose(p_logits, wrong, rtol=1e-4, atol=1e-4)
    assert wrong_direction_fails


def _permute_state(state: E.EnvState, perm: jax.Array, index: jax.Array) -> E.EnvState:
    """The environment state with old character ``c`` relabelled ``perm[c]``."""
    inv = jnp.argsort(perm)
    mapped = jnp.asarray(G.PERMUTED_ACTION)[index]
    recent = jnp.where(state.recent >= 0, mapped[jnp.maximum(state.recent, 0)], -1)
    return E.EnvState(state.window[inv], mapped[state.action], recent, state.t, state.episode_return)


def test_permute_observation_agrees_with_the_environment(real_states, env_setup):
    env, _, _, _ = env_setup
    clips = env.config.episode_clips

    @jax.jit
    def both(state):
        perms, indices = jnp.asarray(G.PERMUTATIONS), jnp.arange(len(G.PERMUTATIONS))
        observed = jax.vmap(lambda p, i: E.observe(_permute_state(state, p, i), clips))(perms, indices)
        obs = E.observe(state, clips)
        permuted = jax.vmap(lambda p, i: N.permute_observation(obs, p, i))(perms, indices)
        return observed, permuted

    for obs, state in real_states:
        # Well-conditioned unit frames only (see canonical_pair): |sum of facings| well above 0.
        assert _facing_sum(state) > 0.3
        observed, permuted = both(state)
        assert_finite((observed, permuted))
        assert_trees_close(observed, permuted, rtol=1e-4, atol=1e-4)
        # Not vacuous: relabelling moves the characters' rows (here for all but the identity).
        moved = np.abs(np.asarray(permuted.characters) - np.asarray(obs.characters)[None]).max(axis=(1, 2))
        assert (moved > 1e-3).sum() == 23
    # The one-pair state's partner matrix and novelty counts are mapped too.
    _, state1 = real_states[1]
    observed, _ = both(state1)
    for p, perm in enumerate(G.PERMUTATIONS):
        a, b = (perm[c] for c in (G.PARTITIONS[5][0]))
        assert observed.partner[p, a, b] == 1.0 and float(observed.partner[p].sum()) == 2.0
        assert float(observed.recent[p, G.PERMUTED_ACTION[p, 5]]) == 1.0
        assert float(observed.recent[p, G.PERMUTED_ACTION[p, 0]]) == 1.0


def test_observation_is_invariant_to_a_rigid_motion_of_the_scene(real_states, env_setup):
    env, _, _, _ = env_setup
    clips = env.config.episode_clips
    motion = rep.CanonicalFrame(jnp.float32(1.1), jnp.asarray([3.0, 0.0, -2.0], jnp.float32))
    observe = jax.jit(lambda s: E.observe(s, clips, allowed=G.allowed_actions(env.config.actions)))
    for obs, state in real_states:
        moved = state._replace(window=rep.features_to_world(state.window, motion))
        assert np.abs(np.asarray(moved.window) - np.asarray(state.window)).max() > 1.0  # really moved
        assert_trees_close(observe(moved), obs, rtol=1e-4, atol=1e-4)


def test_policy_ignores_the_unit_heading(planner_setup, real_states):
    """The unit frame's heading (the summed facings) is arbitrary for two couples facing each
    other: the policy and value must not change when the whole observation turns about the
    centroid (pelvis and facing rotated; velocity and poses are in each character's own frame)."""
    network, params, _ = planner_setup
    heads = jax.jit(lambda o: network.apply(params, o))
    for obs, _ in real_states:
        pi, value = heads(obs)
        for angle in (0.3, np.pi / 2, np.pi):
            c, s_ = np.cos(angle), np.sin(angle)
            turn = jnp.asarray([[c, -s_], [s_, c]], jnp.float32)
            turned = obs._replace(pelvis=obs.pelvis @ turn.T, facing=obs.facing @ turn.T)
            assert np.abs(np.asarray(turned.pelvis - obs.pelvis)).max() > 0.05  # really turned
            pi_t, value_t = heads(turned)
            np.testing.assert_allclose(pi_t.logits, pi.logits, rtol=1e-4, atol=1e-4)
            np.testing.assert_allclose(value_t, value, rtol=1e-4, atol=1e-4)


def test_facing_couples_observation_does_not_flip(env_setup):
    """Two couples facing each other: the summed facing is ~0 and its heading flips with a
    centimetre of sway; the per-character features must not."""
    env, _, _, _ = env_setup
    clips = env.config.episode_clips
    observe = jax.jit(lambda st: E.observe(st, clips))

    def state_of(turn):
        # A facing +Z, B 0.9 m in front facing A (turned by ``turn``); the same couple 3 m aside.
        window = np.stack([character([x, 0.0, z], yaw, W, sway=0.02) for x in (0.0, 3.0)
                           for z, yaw in ((0.0, 0.0), (0.9, np.pi + turn))])
        return E.EnvState(jnp.asarray(window), jnp.int32(0), -jnp.ones(G.NOVELTY_WINDOW, jnp.int32), jnp.int32(1),
                          jnp.float32(0))

    a, b = observe(state_of(0.01)), observe(state_of(-0.01))
    assert np.abs(np.asarray(a.pelvis - b.pelvis)).max() > 1.0  # the unit frame turned half round
    np.testing.assert_allclose(a.characters, b.characters, atol=0.05)


# =========================================================================== GAE


@variants
def test_gae_hand_computed(variant):
    """Two environments, three steps; environment 0's episode ends with step 1."""
    gamma, lam = 0.9, 0.8
    values = jnp.array([[1.0, 0.5], [2.0, -1.0], [0.5, 1.0]])
    rewards = jnp.array([[1.0, 0.0], [0.0, 1.0], [2.0, -1.0]])
    dones = jnp.array([[False, False], [True, False], [False, False]])
    last_value = jnp.array([3.0, 2.0])
    adv, ret = variant(lambda v, r, d, lv: ppo.gae(v, r, d, lv, gamma, lam))(values, rewards, dones, last_value)
    assert adv.shape == ret.shape == (3, 2)
    # Environment 0: step 2 bootstraps from last_value; step 1 ended the episode (no bootstrap,
    # and nothing of step 2 flows back); step 0 bootstraps from step 1's value.
    a2 = 2.0 + 0.9 * 3.0 - 0.5  # 4.2
    a1 = 0.0 - 2.0  # -2
    a0 = (1.0 + 0.9 * 2.0 - 1.0) + 0.9 * 0.8 * a1  # 1.8 - 1.44 = 0.36
    # Environment 1: no episode end.
    b2 = -1.0 + 0.9 * 2.0 - 1.0  # -0.2
    b1 = (1.0 + 0.9 * 1.0 - (-1.0)) + 0.9 * 0.8 * b2  # 2.9 - 0.144 = 2.756
    b0 = (0.0 + 0.9 * -1.0 - 0.5) + 0.9 * 0.8 * b1  # -1.4 + 1.98432 = 0.58432
    expected = np.array([[a0, b0], [a1, b1], [a2, b2]])
    np.testing.assert_allclose(adv, expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(expected[:, 0], [0.36, -2.0, 4.2], atol=1e-9)
    np.testing.assert_allclose(ret, expected + np.asarray(values), rtol=1e-5, atol=1e-6)


# =========================================================================== PPO loss pieces


def table_policy(params, index):
    """A policy whose logits and value for sample ``index`` are rows of a table, so that the
    loss's gradient per sample can be read off directly."""
    return distrax.Categorical(logits=params["logits"][index]), params["value"][index]


def table_batch(params, actions, ratio, old_value):
    """A batch whose old log-probabilities make ``new / old == ratio`` per sample."""
    n = len(actions)
    log_prob = jax.nn.log_softmax(params["logits"])[jnp.arange(n), actions] - jnp.log(jnp.asarray(ratio))
    return ppo.Transition(done=jnp.zeros(n, bool), action=jnp.asarray(actions), value=jnp.asarray(old_value),
                          reward=jnp.zeros(n), log_prob=log_prob, obs=jnp.arange(n), info={})


def loss_and_grad(config):
    return jax.jit(jax.value_and_grad(lambda p, b, a, t: ppo.ppo_loss(p, table_policy, b, a, t, config),
                                      has_aux=True))


def test_ppo_loss_with_identical_params_is_the_plain_policy_gradient(planner_setup):
    network, params, _ = planner_setup
    obs = jax.tree_util.tree_map(lambda *x: jnp.stack(x), *[synthetic_observation(s) for s in range(6)])
    actions = jnp.array([0, 3, 9, 1, 5, 2])
    advantages = jnp.array([1.0, -2.0, 0.5, 3.0, -1.0, 0.0])
    offsets = jnp.array([0.1, -0.05, 0.15, 0.0, 0.1, -0.1])  # targets within clip_eps of the old value
    config = PPO
    only_actor = dataclasses.replace(config, vf_coef=0.0, ent_coef=0.0)

    @jax.jit
    def pieces(params):
        pi, value = jax.vmap(lambda o: network.apply(params, o))(obs)
        # Old log-probabilities and values from the same parameters: the ratio is 1.
        batch = ppo.Transition(jnp.zeros(6, bool), actions, value, jnp.zeros(6), pi.log_prob(actions), obs, {})
        targets = value + offsets
        loss = lambda p, c: ppo.ppo_loss(p, network.apply, batch, advantages, targets, c)  # noqa: E731
        total, aux = loss(params, config)
        g_actor = jax.grad(lambda p: loss(p, only_actor)[0])(params)
        # The policy gradient -mean(adv_n * grad log pi) (at ratio 1, d ratio = d log pi).
        adv_n = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
        g_plain = jax.grad(lambda p: -jnp.mean(adv_n * jax.vmap(
            lambda o, a: network.apply(p, o)[0].log_prob(a))(obs, actions)))(params)
        return total, aux, value, targets, pi.entropy(), g_actor, g_plain

    total, (value_loss, actor, entropy), value, targets, entropies, g_actor, g_plain = pieces(params)
    # Ratio 1 everywhere: the clipped surrogate is -mean(normalised advantages) = 0.
    assert abs(float(actor)) < 1e-6
    np.testing.assert_allclose(value_loss, 0.5 * np.mean((np.asarray(value) - np.asarray(targets)) ** 2), rtol=1e-5)
    np.testing.assert_allclose(entropy, np.mean(np.asarray(entropies)), rtol=1e-5)
    np.testing.assert_allclose(total, actor + config.vf_coef * value_loss - config.ent_coef * entropy, rtol=1e-5,
                               atol=1e-7)
    assert_trees_close(g_actor, g_plain, rtol=1e-4, atol=1e-6)
    assert max(float(jnp.abs(g).max()) for g in jax.tree_util.tree_leaves(g_plain)) > 1e-4


def test_ppo_loss_clips_the_ratio():
    rng = np.random.default_rng(0)
    params = {"logits": jnp.asarray(rng.normal(size=(5, G.NUM_ACTIONS)), jnp.float32), "value": jnp.zeros(5)}
    actions = jnp.array([1, 4, 7, 0, 9])
    eps = PPO.clip_eps
    ratio = np.array([1.5, 1.0, 1.5, 0.7, 0.7])
    advantages = jnp.array([2.0, -1.0, -3.0, 2.0, -1.0])  # normalised signs: + - - + -
    a = np.asarray(advantages)
    adv_n = (a - a.mean()) / (a.std() + 1e-8)
    assert (np.sign(adv_n) == [1, -1, -1, 1, -1]).all()
    batch = table_batch(params, actions, ratio, old_value=jnp.zeros(5))
    config = dataclasses.replace(PPO, ent_coef=0.0)
    (_, (_, actor, _)), grads = loss_and_grad(config)(params, batch, advantages, jnp.zeros(5))
    # Sample 0: ratio > 1 + eps with a positive advantage -> (1 + eps) A, a constant.
    # Sample 2: ratio > 1 + eps, negative advantage -> the unclipped ratio A is the minimum.
    # Sample 3: ratio < 1 - eps, positive advantage -> unclipped. Sample 4: ratio < 1 - eps,
    # negative advantage -> (1 - eps) A, a constant.
    used = np.array([1 + eps, 1.0, 1.5, 0.7, 1 - eps])
    np.testing.assert_allclose(actor, -np.mean(used * adv_n), rtol=1e-5)
    row_grad = np.abs(np.asarray(grads["logits"])).max(axis=1)
    assert row_grad[0] == 0.0 and row_grad[4] == 0.0, row_grad
    assert (row_grad[[1, 2, 3]] > 1e-3).all(), row_grad


def test_ppo_loss_clips_the_value():
    params = {"logits": jnp.zeros((3, G.NUM_ACTIONS)), "value": jnp.array([1.0, 1.0, 0.1])}
    batch = table_batch(params, jnp.array([0, 1, 2]), np.ones(3), old_value=jnp.zeros(3))
    targets = jnp.array([1.0, 0.0, 1.0])
    config = PPO  # clip_eps 0.2
    (_, (value_loss, _, _)), grads = loss_and_grad(config)(params, batch, jnp.array([1.0, 0.0, -1.0]), targets)
    # 0: moved 1.0 from its old value 0 -> clipped to 0.2; max(0, (0.2 - 1)^2) = 0.64, flat in v.
    # 1: the same move away from its target: max((1 - 0)^2, (0.2 - 0)^2) = 1.0, unclipped.
    # 2: within the clip range: (0.1 - 1)^2 = 0.81.
    np.testing.assert_allclose(value_loss, 0.5 * (0.64 + 1.0 + 0.81) / 3, rtol=1e-5)
    # d/dv of vf_coef * 0.5 * mean(...): 0 for the clipped sample, (v - target) * vf / 3 otherwise.
    np.testing.assert_allclose(grads["value"], [0.0, config.vf_coef * 1.0 / 3, config.vf_coef * -0.9 / 3],
                               rtol=1e-5, atol=1e-7)


def test_ppo_loss_entropy_of_uniform_logits():
    params = {"logits": jnp.zeros((4, G.NUM_ACTIONS)), "value": jnp.zeros(4)}
    batch = table_batch(params, jnp.array([0, 3, 6, 9]), np.ones(4), old_value=jnp.zeros(4))
    (total, (value_loss, actor, entropy)), _ = loss_and_grad(PPO)(params, batch, jnp.array([1.0, -1.0, 2.0, 0.0]),
                                                                  jnp.zeros(4))
    np.testing.assert_allclose(entropy, np.log(10.0), rtol=1e-6)
    np.testing.assert_allclose(total, actor + PPO.vf_coef * value_loss - PPO.ent_coef * np.log(10.0), rtol=1e-5,
                               atol=1e-7)
    rng = np.random.default_rng(0)
    peaked = {"logits": jnp.asarray(5.0 * rng.normal(size=(4, G.NUM_ACTIONS)), jnp.float32), "value": jnp.zeros(4)}
    (_, (_, _, lower)), _ = loss_and_grad(PPO)(peaked, table_batch(peaked, jnp.array([0, 3, 6, 9]), np.ones(4),
                                                                   jnp.zeros(4)), jnp.ones(4), jnp.zeros(4))
    assert float(lower) < np.log(10.0) - 0.5


# =========================================================================== train end to end


@pytest.fixture(scope="module")
def trainer(env_setup):
    env, params, _, _ = env_setup
    t = ppo.make_train(PPO, env, params)
    return t, jax.jit(t.init), jax.jit(t.train_chunk, static_argnums=1)


@pytest.fixture(scope="module")
def trained(trainer):
    t, _, _ = trainer
    return jax.jit(t.train)(KEY)


def test_train_compiles_runs_and_changes_the_planner(trainer, trained):
    _, init, _ = trainer
    runner, metrics = trained
    assert_finite((runner, metrics))
    for name, m in metrics.items():
        assert np.shape(m) == (PPO.num_updates,), name
    np.testing.assert_array_equal(metrics["update"], [1, 2])
    assert int(runner.update) == 2 and int(runner.train_state.step) == 2  # 1 epoch x 1 minibatch each
    # episode_clips = 2 and 2 steps per update: each environment ends one episode per update.
    np.testing.assert_array_equal(metrics["episodes"], [PPO.num_envs] * 2)
    assert (np.asarray(metrics["entropy"]) <= np.log(10.0) + 1e-5).all()
    assert (np.asarray(metrics["r_smooth"]) > 0.0).all() and (np.asarray(metrics["r_div"]) >= 0.0).all()
    start = init(KEY)
    change = [float(jnp.abs(a - b).max()) for a, b in zip(jax.tree_util.tree_leaves(runner.train_state.params),
                                                            jax.tree_util.tree_leaves(start.train_state.params))]
    assert max(change) > 1e-5, "the planner's parameters did not move"
    assert runner.obs.poses.shape == (PPO.num_envs, 4, 66 * len(E.OBS_POSE_FRAMES))


def test_chunks_equal_train_and_checkpoint_resumes_identically(trainer, trained, tmp_path):
    _, init, chunk = trainer
    runner, metrics = trained
    # A restored checkpoint holds plain arrays, without the weak type TrainState.create gives
    # ``step``; starting from plain arrays too keeps every chunk call on one compiled program.
    first, m1 = chunk(jax.device_get(init(KEY)), 1)
    second, m2 = chunk(first, 1)
    # Two programs (one chunk of two updates, two of one) round differently. A parameter whose
    # gradient is round-off (a bias near 0) is moved by Adam's normalised step of that round-off:
    # on an AMD EPYC one such leaf came out -1.3e-7 against -1.65e-6. atol 1e-5 is still far below
    # one Adam step (about the learning rate, PPOConfig.lr 3e-3 at the start of the anneal), so a
    # chunk that trained differently fails.
    assert_trees_close(second, runner, rtol=1e-5, atol=1e-5)
    assert_trees_close(jax.tree_util.tree_map(lambda a, b: jnp.concatenate([a, b]), m1, m2), metrics,
                       rtol=1e-5, atol=1e-6)
    # Save after the first chunk, load into a fresh runner's structure, continue.
    path = checkpoint.save(tmp_path / "runner.msgpack", first, {"rows": 1})
    restored, meta = checkpoint.load(path, init(jax.random.PRNGKey(7)))
    assert meta == {"rows": 1}
    assert jax.tree_util.tree_structure(restored) == jax.tree_util.tree_structure(first)
    assert_trees_equal(restored, first)
    for a, b in zip(jax.tree_util.tree_leaves(restored), jax.tree_util.tree_leaves(first)):
        assert np.asarray(a).dtype == np.asarray(b).dtype
    resumed, m_resumed = chunk(restored, 1)
    assert_trees_equal(resumed, second)
    assert_trees_equal(m_resumed, m2)


# =========================================================================== experiments.ppo


MAIN_FLAGS = ["--envs", "2", "--scene-characters", "4", "--rollout-steps", "2", "--num-minibatches", "1", "--update-epochs", "1",
              "--eval-episodes", "4", "--ddim-steps", "1", "--first-clip-steps", "0", "--bank-size", "4", "--episode-clips", "2",
              "--chunk", "1", "--hidden", "16",
              "--reach-m", "0"]  # the tiny random model's dancers wander metres apart: no unit would re-group


def _run_main(argv: list[str]) -> tuple[dict, str]:
    from experiments import ppo as main_ppo

    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        result = main_ppo.main(argv)
    return result, stdout.getvalue()


def _read_curve(path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory, denoiser_params):
    """``experiments.ppo`` with two updates on a tiny model file; what it wrote, snapshotted
    before any test resumes the run."""
    tmp = tmp_path_factory.mktemp("ppo")
    rng = np.random.default_rng(0)
    frames = 40
    windows = []
    for k in range(6):  # varied placement, speed and sway: per-feature std away from its floor
        pair = canonical_pair(frames, speed=0.01 * k, sway=0.01 * k)
        frame = rep.CanonicalFrame(jnp.float32(rng.uniform(-np.pi, np.pi)),
                                   jnp.asarray([rng.uniform(-2, 2), 0.0, rng.uniform(-2, 2)], jnp.float32))
        windows.append(np.asarray(rep.features_to_world(jnp.asarray(pair), frame)))
    stats = rep.compute_norm_stats(np.stack(windows))
    model = pretrained.make_model(TINY, denoiser_params, stats, ("salsa",))
    model_path = pretrained.save_model_file(tmp / "tiny.msgpack", model)
    out = tmp / "run"
    argv = MAIN_FLAGS + ["--model", str(model_path), "--out", str(out)]
    result, stdout = _run_main(argv + ["--num-updates", "2"])
    shutil.copy(out / "planner.msgpack", tmp / "planner_2.msgpack")
    return {
        "argv": argv, "out": out, "result": result, "stdout": stdout, "model_path": model_path,
        "planner": tmp / "planner_2.msgpack", "curve": _read_curve(out / "learning_curve.csv"),
        "checkpoint_meta": checkpoint.load(out / "checkpoint.msgpack")[1],
    }


def test_ppo_main_outputs(ppo_run):
    result, stdout = ppo_run["result"], ppo_run["stdout"]
    assert json.loads(stdout.strip().splitlines()[-1]) == result, "the JSON line comes last"
    for name in ("learned", "random", "keep_partners"):
        assert np.isfinite(result[f"{name}_return"]), name
        assert np.isfinite(result[f"{name}_return_stderr"]) and result[f"{name}_return_stderr"] >= 0.0, name
    for name in ("train_seconds", "compile_seconds"):
        assert np.isfinite(result[name]) and result[name] >= 0.0, name
    assert result["eval_episodes"] == 4
    # What each policy did: 4 episodes x 2 clips of actions; keeping partners never re-groups,
    # random re-grouping (1 in 10 keeps a given grouping) nearly always does.
    for name in ("learned", "random", "keep_partners", "learned_sampled", "hold_then_repair"):
        hist = result[f"{name}_action_histogram"]
        assert len(hist) == G.NUM_ACTIONS and sum(hist) == 4 * 2, (name, hist)
        assert 0.0 <= result[f"{name}_regroup_share"] <= 1.0, name
    assert result["keep_partners_regroup_share"] == 0.0
    assert result["random_regroup_share"] >= 0.5
    out = ppo_run["out"]
    raw, meta = checkpoint.load(ppo_run["planner"])
    assert meta["kind"] == "planner" and meta["planner"] == {"hidden": 16, "layers": ppo.PPOConfig().layers}
    assert meta["episode_clips"] == 2 and meta["reach_m"] == 0.0 and "params" in raw
    network, params, _ = load_planner(ppo_run["planner"])
    assert network.config.hidden == 16 and jax.tree_util.tree_leaves(params)
    assert (out / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = ppo_run["curve"]
    assert [int(float(r["update"])) for r in rows] == [1, 2]
    assert [int(r["env_steps"]) for r in rows] == [4, 8]
    assert all(np.isfinite(float(r["mean_reward"])) for r in rows)
    ckpt_meta = ppo_run["checkpoint_meta"]
    assert len(ckpt_meta["rows"]) == 2 and ckpt_meta["config"]["ppo"]["num_updates"] == 2


def test_hold_then_repair_hand_made():
    """Keeps until the grouping is ``hold`` clips old, then the least-met other matching."""
    from mcia.planner import hold_then_repair

    partner = jnp.zeros((4, 4)).at[0, 1].set(1).at[1, 0].set(1).at[2, 3].set(1).at[3, 2].set(1)  # (0,1),(2,3)
    met = partner.at[0, 2].set(1).at[2, 0].set(1)  # 0 and 2 were grouped lately: matching 1 is "met"
    obs = E.Observation(*(jnp.zeros(1),) * 4, partner=partner, recent=jnp.zeros(G.NUM_ACTIONS).at[0].set(1),
                        progress=jnp.float32(0), met=met, allowed=G.allowed_actions("all"))
    choose = jax.jit(hold_then_repair, static_argnums=1)
    assert int(choose(obs, 2)) == 0  # one clip old: keep
    older = obs._replace(recent=obs.recent.at[0].set(2))
    assert int(choose(older, 2)) == 2  # two clips: (0,3),(1,2), the matching nobody met
    assert int(choose(older, 3)) == 0


def test_ppo_main_resumes_with_more_updates(ppo_run):
    """Running the same command with ``--num-updates 3`` continues the run from update 2."""
    result, stdout = _run_main(ppo_run["argv"] + ["--num-updates", "3"])
    assert "resuming" in stdout and "update 2" in stdout
    rows = _read_curve(ppo_run["out"] / "learning_curve.csv")
    assert [int(float(r["update"])) for r in rows] == [1, 2, 3]
    assert rows[:2] == ppo_run["curve"], "the first two updates were not kept"
    assert result["env_steps"] == 12
    assert len(checkpoint.load(ppo_run["out"] / "checkpoint.msgpack")[1]["rows"]) == 3


def test_loaded_policy_runs_in_a_scene_rollout(ppo_run):
    policy = load_policy(ppo_run["planner"])
    network, params, meta = load_planner(ppo_run["planner"])
    model = pretrained.load_model(ppo_run["model_path"])
    net = model.net()
    config = dataclasses.replace(CFG, sampler=SamplerConfig(num_steps=1))
    scene, _ = jax.jit(SC.start_scene, static_argnums=(2, 3))(net, jax.random.PRNGKey(1), 8, config)
    assert scene.units.shape == (2, 4)
    # Units kept (reform_every=0), so the characters' memory reads back as the actions taken.
    scene2, clips = jax.jit(lambda n, k, s: SC.rollout(n, k, s, 2, policy, config, reform_every=0))(
        net, jax.random.PRNGKey(2), scene)
    assert_finite((scene2, clips))
    assert clips.actions.shape == (2, 2) and clips.positions.shape == (2, 8, NEW, NUM_JOINTS, 3)
    assert ((np.asarray(clips.actions) >= 0) & (np.asarray(clips.actions) < G.NUM_ACTIONS)).all()
    # Trained with the default action set: two full units, so only matchings are ever chosen.
    assert meta["actions"] == "partnered" and (np.asarray(clips.actions) < G.NUM_MATCHINGS).all()
    # The greedy policy is the planner's most likely re-grouping of each unit's observation.
    logits = jax.jit(lambda s: jax.vmap(lambda o: network.apply(params, o)[0].logits)(
        scene_observations(s, meta["episode_clips"], planner_action_set(meta))))(scene)
    np.testing.assert_array_equal(clips.actions[0], np.argmax(np.asarray(logits), axis=1))
    np.testing.assert_array_equal(clips.partner[0], SC.apply_actions(scene.partner, scene.units, clips.actions[0]))
    np.testing.assert_array_equal(SC.unit_recent(scene2)[:, :2], np.asarray(clips.actions)[::-1].T)
    # The caller's reach limit, not the checkpoint's (0 here), is what the observation marks: with a
    # limit below every unit's spread each unit may only keep its grouping, and the greedy policy does.
    spread = np.asarray(SC.unit_spread(scene))
    assert spread.min() > 0.05, spread
    tight = load_policy(ppo_run["planner"], reach_m=0.05)
    kept = jax.jit(tight)(jax.random.PRNGKey(3), scene)
    np.testing.assert_array_equal(kept, SC.unit_actions(scene.partner, scene.units))
    obs = jax.jit(lambda s: scene_observations(s, meta["episode_clips"], planner_action_set(meta), 0.05))(scene)
    np.testing.assert_array_equal(obs.allowed, jax.nn.one_hot(SC.unit_actions(scene.partner, scene.units), G.NUM_ACTIONS))


# =========================================================================== the scene world


# The tests by hand are of eqs. 13-15, with every swap carried out (no reach limit: the random tiny
# model's dancers can wander metres apart within a clip).
SCENE_ENV = E.EnvConfig(space=CFG, episode_clips=2, novelty_window=3, scene_characters=6, spacing=2.0,
                         reach_m=0.0, **E.PAPER_REWARD)


@pytest.fixture(scope="module")
def scene_setup(env_setup):
    """A SceneEnv of 6 characters (capacity 8: two units, the second holding two fillers)."""
    _, params, _, _ = env_setup
    env = E.SceneEnv(SCENE_ENV)
    return env, params, jax.jit(env.reset), jax.jit(env.step)


def test_scene_env_reset_is_the_evaluation_grid(scene_setup):
    env, params, reset, _ = scene_setup
    assert env.units == 2 and env.action_shape == (2,)
    obs, state = reset(KEY, params)
    scene = state.scene
    assert obs.poses.shape == (2, 4, 66 * len(E.OBS_POSE_FRAMES)) and obs.recent.shape == (2, G.NUM_ACTIONS)
    assert sorted(np.asarray(scene.units).reshape(-1).tolist()) == list(range(8))
    np.testing.assert_array_equal(scene.real, [1, 1, 1, 1, 1, 1, 0, 0])
    np.testing.assert_array_equal(scene.observed, scene.real)
    assert scene.memory.shape == (8, 3)
    np.testing.assert_array_equal(scene.units, SC.scene_units(scene))
    # Each real pair starts at its grid point (2 m apart): its A's pelvis where the bank window's
    # was, 5 cm from the window's origin (the test skeleton's pelvis is off its centre line).
    _, origin = SC.placement_frames(6, 8, 2.0, "random", KEY)
    hips = np.asarray(rep.features_to_positions(scene.window[:, 0]))[:, 0, [0, 2]]
    for p in range(3):
        assert np.linalg.norm(hips[2 * p] - origin[p, [0, 2]]) < 0.06, p
    assert float(jnp.abs(scene.window[6:]).max()) == 0.0, "fillers hold no placed window"
    # Everyone keeps their partner at first: the current grouping is the only recent one.
    np.testing.assert_array_equal(obs.recent.sum(axis=1), [1, 1])
    np.testing.assert_array_equal(obs.progress, [0.0, 0.0])


def test_scene_env_step_rewards_every_unit_on_its_raw_clip(scene_setup):
    env, params, reset, step = scene_setup
    _, state = reset(KEY, params)
    scene = state.scene
    actions = jnp.array([4, 0], jnp.int32)
    recent = SC.unit_recent(scene)
    obs, stepped, r, done, info = step(jax.random.PRNGKey(5), state, actions, params)
    assert_finite((obs, stepped, r, info))
    assert r.shape == (2,) and not bool(done)
    new = stepped.scene
    np.testing.assert_array_equal(new.units, SC.scene_units(new))  # re-formed for the next clip
    assert int(new.clip) == 1 and np.allclose(obs.progress, 0.5)
    chosen, real = np.asarray(SC.apply_actions(scene.partner, scene.units, actions)), np.asarray(scene.real) > 0
    want_partner = [int(p) if real[c] and p >= 0 and real[p] else -1 for c, p in enumerate(chosen)]
    np.testing.assert_array_equal(new.partner, want_partner)  # a real character beside a filler dances alone
    # By hand: each unit's window (no seam blending: the raw clip is the output) and reward().
    for u in range(2):
        want, parts = E.reward(new.window[scene.units[u]], CFG.observed, recent[u], actions[u], params.smooth_sigma2,
                               1.0, scene.real[scene.units[u]])
        np.testing.assert_allclose(r[u], want, rtol=1e-5)
    assert float(info["r_div"]) == pytest.approx(float(jnp.mean((recent != actions[:, None]).all(axis=1))))
    np.testing.assert_allclose(stepped.episode_return, jnp.mean(r), rtol=1e-6)
    # The fillers' seams do not count: unit 1 holds characters 6 and 7 (imaginary).
    energy = E.seam_jerk_energy(rep.features_to_positions(new.window[scene.units[1]]), CFG.observed)
    real1 = np.asarray(scene.real[scene.units[1]])
    np.testing.assert_allclose(info["seam_jerk"][1], float((energy * real1).sum() / real1.sum()), rtol=1e-5)
    # The second clip ends the episode; the auto-reset starts a fresh scene.
    obs2, state2, _, done2, _ = step(jax.random.PRNGKey(6), stepped, jnp.array([0, 0]), params)
    assert bool(done2) and int(state2.scene.clip) == 0 and float(state2.episode_return) == 0.0
    np.testing.assert_array_equal(obs2.progress, [0.0, 0.0])


def test_rule_policy_holds_then_moves_to_a_new_matching(scene_setup):
    """The hand-made rule as a scene policy (``policy_by_name("hold_then_repair:2")``): at the
    start every unit keeps its grouping (it has lasted one clip); after one kept clip a unit of four
    real dancers moves to a matching other than its current one, and is the same under jit."""
    from mcia.planner import policy_by_name

    env, params, reset, step = scene_setup
    _, state = reset(KEY, params)
    rule = jax.jit(policy_by_name("hold_then_repair:2"))
    first = rule(KEY, state.scene)
    assert first.shape == (2,) and first.dtype == jnp.int32
    np.testing.assert_array_equal(first, SC.keep_policy(KEY, state.scene))
    _, kept, _, _, _ = step(jax.random.PRNGKey(5), state, first, params)
    scene = kept.scene
    second = np.asarray(rule(KEY, scene))
    full = int(np.argmax(np.asarray(scene.real)[np.asarray(scene.units)].sum(axis=1) == 4))  # the unit of 4 reals
    current = int(SC.unit_actions(scene.partner, scene.units)[full])
    assert second[full] != current and second[full] < G.NUM_MATCHINGS, (second, current)
    np.testing.assert_array_equal(second, policy_by_name("hold_then_repair:2")(KEY, scene))
    np.testing.assert_array_equal(policy_by_name("hold_then_repair:3")(KEY, scene)[full], current)


@pytest.mark.parametrize("name", ["hold_then_repair:0", "hold_then_repair:x", "hold_then_repair:"])
def test_rule_policy_names_a_bad_hold(name):
    from mcia.planner import policy_by_name

    with pytest.raises(ValueError, match="--planner 'hold_then_repair:.*': the rule's hold after ':'"):
        policy_by_name(name)


def test_scene_env_unit_out_of_reach_keeps_its_grouping(scene_setup):
    """With a reach limit between the two units' spreads, the wider unit's observation allows only
    its current grouping, and a step keeps that grouping whatever the action (the transitions
    and partners say so); with no limit the same swap is carried out."""
    _, params, reset, _ = scene_setup
    _, state = reset(KEY, params)
    scene = state.scene
    spread = np.asarray(SC.unit_spread(scene))
    far = int(np.argmax(spread))
    assert spread[far] - spread[1 - far] > 0.3, spread
    reach = float(spread.mean())
    swap = jnp.array([1, 1], jnp.int32)  # the matching (0,2), (1,3)
    current = np.asarray(SC.unit_actions(scene.partner, scene.units))
    assert (current != 1).all()
    results = {}
    for limit in (reach, 0.0):
        env = E.SceneEnv(dataclasses.replace(SCENE_ENV, reach_m=limit))
        obs, state = jax.jit(env.reset)(KEY, params)
        if limit > 0:
            np.testing.assert_array_equal(obs.allowed[far], np.eye(G.NUM_ACTIONS)[current[far]])
            near = G.allowed_actions(SCENE_ENV.actions, scene.real[scene.units[1 - far]])
            np.testing.assert_array_equal(obs.allowed[1 - far], near)
        else:
            np.testing.assert_array_equal(obs.allowed[far], G.allowed_actions(SCENE_ENV.actions, scene.real[scene.units[far]]))
        results[limit] = jax.jit(env.step)(jax.random.PRNGKey(5), state, swap, params)
    want = np.where(np.arange(2) == far, current, 1)
    for limit, acted in ((reach, want), (0.0, np.ones(2, np.int32))):
        stepped, info = results[limit][1], results[limit][4]
        chosen, real = np.asarray(SC.apply_actions(scene.partner, scene.units, jnp.asarray(acted))), np.asarray(scene.real) > 0
        np.testing.assert_array_equal(stepped.scene.partner,
                                      [int(p) if real[c] and p >= 0 and real[p] else -1 for c, p in enumerate(chosen)])
        np.testing.assert_array_equal(info["transitions"], G.transitions(jnp.asarray(current), jnp.asarray(acted)))
        np.testing.assert_array_equal(info["actions"], acted)  # what ppo.evaluate reports
    with pytest.raises(ValueError, match="reach_m must be >= 0"):
        E.EnvConfig(reach_m=-1.0)


def test_ppo_trains_every_unit_of_a_scene(scene_setup):
    env, params, _, _ = scene_setup
    config = dataclasses.replace(PPO, num_minibatches=2)
    t = ppo.make_train(config, env, params)
    runner, metrics = jax.jit(t.train)(KEY)
    assert_finite((runner, metrics))
    assert runner.obs.poses.shape == (config.num_envs, 2, 4, 66 * len(E.OBS_POSE_FRAMES))
    np.testing.assert_array_equal(metrics["episodes"], [config.num_envs] * config.num_updates)
    assert int(runner.train_state.step) == config.num_updates * 2  # 2 minibatches of 2 x 2 x 2 agent-steps
    with pytest.raises(ValueError, match="divisible"):
        ppo.make_train(dataclasses.replace(PPO, num_minibatches=3), env, params)
    # evaluate: every unit acts; keeping partners never re-groups, its return is the units' mean.
    keep = jax.jit(lambda k: ppo.evaluate(lambda key, o: _keep(o), env, params, k, 2))
    returns, actions, changed = keep(KEY)
    assert returns.shape == (2,) and actions.shape == (2, 2, 2) and changed.shape == (2, 2, 2)
    assert float(changed.max()) == 0.0 and np.isfinite(np.asarray(returns)).all()


def _keep(obs: E.Observation) -> jax.Array:
    from mcia.planner import keep_action

    return keep_action(obs)


def test_scene_env_partner_novelty_follows_the_characters(scene_setup):
    """With ``novelty="partners"`` each unit's r_div is whether it gives someone a partner that
    character has not met in its memory (the scene's per-character record), and the observation's
    ``met`` matrix reads the same record."""
    _, params, reset, _ = scene_setup
    env = E.SceneEnv(dataclasses.replace(SCENE_ENV, novelty="partners"))
    _, state = reset(KEY, params)
    scene = state.scene
    keep = SC.unit_actions(scene.partner, scene.units)
    swap = jnp.array([1, 1], jnp.int32)  # the matching (0,2), (1,3): new partners in a unit of two real pairs
    step = jax.jit(env.step)  # one program for both actions
    _, _, r_keep, _, info_keep = step(jax.random.PRNGKey(5), state, keep, params)
    obs, stepped, _, _, info = step(jax.random.PRNGKey(5), state, swap, params)
    want = [bool(E.new_partner(scene.units[u], scene.memory[scene.units[u]], swap[u], scene.real[scene.units[u]]))
            for u in range(2)]
    assert want[0] and float(info_keep["r_div"]) == 0.0
    assert float(info["r_div"]) == pytest.approx(np.mean(want))
    new = stepped.scene
    for u in range(2):
        members = new.units[u]
        np.testing.assert_array_equal(obs.met[u], E.met_matrix(members, new.memory[members]))


def test_scene_env_tenure_earns_the_novelty(scene_setup):
    """``div_tenure=2``: a change after one clip together earns no r_div, a change after two
    clips the whole; tenure is read from each character's memory (fillers not counted)."""
    _, params, reset, _ = scene_setup
    env = E.SceneEnv(dataclasses.replace(SCENE_ENV, div_tenure=2))
    step = jax.jit(env.step)
    _, state = reset(KEY, params)
    scene = state.scene
    swap = jnp.array([1, 1], jnp.int32)  # new partners for every real character of unit 0
    novel = np.asarray((SC.unit_recent(scene) != swap[:, None]).all(axis=1), np.float32)
    assert novel[0] == 1.0
    np.testing.assert_array_equal(E.tenure(scene.memory), np.ones(8))
    _, _, _, _, early = step(jax.random.PRNGKey(5), state, swap, params)
    assert float(early["r_div"]) == 0.0
    _, kept, _, _, _ = step(jax.random.PRNGKey(5), state, SC.unit_actions(scene.partner, scene.units), params)
    later = kept.scene
    real = np.asarray(later.real) > 0
    np.testing.assert_array_equal(np.asarray(E.tenure(later.memory))[real], 2)
    swap2 = jnp.asarray([_new_matching(later, u) for u in range(2)], jnp.int32)
    novel2 = np.asarray((SC.unit_recent(later) != swap2[:, None]).all(axis=1), np.float32)
    _, _, _, _, late = step(jax.random.PRNGKey(6), kept, swap2, params)
    assert novel2.max() == 1.0 and float(late["r_div"]) == pytest.approx(novel2.mean())


def _new_matching(scene, u: int) -> int:
    """A matching unit ``u`` of ``scene`` has not used in its recent groupings (0 if none)."""
    recent = np.asarray(SC.unit_recent(scene))[u]
    return next((m for m in range(G.NUM_MATCHINGS) if m not in recent), 0)


def test_policy_by_name_names_the_flag_of_a_bad_name(tmp_path):
    from mcia.planner import policy_by_name

    assert callable(policy_by_name("random")) and callable(policy_by_name("keep"))
    with pytest.raises(ValueError, match="--planner 'nobody': not 'learned', 'random', 'keep'"):
        policy_by_name("nobody")
    with pytest.raises(ValueError, match="--planners '.*missing.msgpack': not"):
        policy_by_name(str(tmp_path / "missing.msgpack"), flag="--planners")


# =========================================================================== action sets


def test_allowed_actions_hand_made():
    """``partnered`` allows the actions with the most pairs of two real members."""
    allowed = jax.jit(G.allowed_actions, static_argnums=0)
    ones = lambda *idx: np.isin(np.arange(G.NUM_ACTIONS), idx).astype(np.float32)  # noqa: E731
    np.testing.assert_array_equal(allowed("all", None), np.ones(G.NUM_ACTIONS))
    np.testing.assert_array_equal(allowed("matchings", jnp.array([1.0, 1.0, 0.0, 0.0])), ones(0, 1, 2))
    np.testing.assert_array_equal(allowed("partnered", jnp.ones(4)), ones(0, 1, 2))
    # Real 0 and 1, fillers 2 and 3: the matching (0,1),(2,3) and the pair (0,1) with two singles.
    np.testing.assert_array_equal(allowed("partnered", jnp.array([1.0, 1.0, 0.0, 0.0])), ones(0, 3))
    # Three real: every matching holds one real pair, as do the pairs (0,1), (0,2), (1,2) alone.
    np.testing.assert_array_equal(allowed("partnered", jnp.array([1.0, 1.0, 1.0, 0.0])), ones(0, 1, 2, 3, 4, 6))
    with pytest.raises(ValueError, match="action set"):
        G.allowed_actions("pairs")
    with pytest.raises(ValueError, match="actions must be one of"):
        E.EnvConfig(actions="pairs")


def test_partnered_planner_never_picks_a_single_in_a_full_unit(scene_setup, planner_setup):
    """In a scene env with ``actions="partnered"`` each unit's observation allows what
    :func:`G.allowed_actions` says for its members, and the planner gives every other action
    probability 0 (sampled and greedy), while the environment still carries out any action."""
    _, params, _, _ = scene_setup
    network, planner_params, _ = planner_setup
    env = E.SceneEnv(dataclasses.replace(SCENE_ENV, actions="partnered"))
    obs, state = jax.jit(env.reset)(KEY, params)
    scene = state.scene
    for u in range(env.units):
        np.testing.assert_array_equal(obs.allowed[u], G.allowed_actions("partnered", scene.real[scene.units[u]]))
    full = [u for u in range(env.units) if float(scene.real[scene.units[u]].sum()) == 4]
    assert full, "the test scene has a unit of four real characters"
    pi, _ = jax.jit(jax.vmap(lambda o: network.apply(planner_params, o)))(obs)
    probs = np.asarray(pi.probs)
    np.testing.assert_array_equal(probs[np.asarray(obs.allowed) == 0], 0.0)
    assert (probs[full[0], : G.NUM_MATCHINGS] > 0).all()
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, rtol=1e-5)
    assert np.isfinite(np.asarray(pi.entropy())).all()
    samples = np.asarray(jax.vmap(lambda k: pi.sample(seed=k))(jax.random.split(KEY, 64)))  # [64, U]
    assert (np.take_along_axis(np.asarray(obs.allowed), samples.T, axis=1) == 1).all()
    # The world is the same: a single is still carried out when asked for (random re-grouping).
    singles = jnp.full(env.action_shape, G.NUM_ACTIONS - 1, jnp.int32)
    _, stepped, _, _, _ = jax.jit(env.step)(jax.random.PRNGKey(3), state, singles, params)
    assert (np.asarray(stepped.scene.partner)[np.asarray(scene.units[full[0]])] == -1).all()


def test_planner_action_set_of_old_checkpoints():
    assert planner_action_set({}) == "all"
    assert planner_action_set({"matchings_only": True}) == "matchings"
    assert planner_action_set({"actions": "partnered", "matchings_only": False}) == "partnered"
