"""PPO for the transition planner, in the purejaxrl style (docs/METHOD.md §6).

``make_train(config, env, env_params)`` returns pure functions: ``init(key) -> RunnerState``,
``update(runner) -> (runner, metrics)`` (one PPO update: a ``lax.scan`` over environment steps
with ``vmap`` over environments, the GAE scan, epochs and minibatches), ``train_chunk(runner,
n)`` (a ``lax.scan`` of ``n`` updates) and ``train(key)`` (init and the scan over all updates: one
compiled program). Long runs call ``train_chunk`` from a loop that shows progress and writes
checkpoints between chunks; the maths is the same function either way.

An environment whose ``action_shape`` is ``(U,)`` (:class:`mcia.interaction.env.SceneEnv`) has
``U`` agents per environment sharing the policy: observations, actions, values and rewards carry
a ``[U]`` axis after the environment axis, ``done`` is broadcast over it, GAE runs per agent and
the minibatches are drawn from all ``steps x envs x U`` agent-steps.

Given a ``mesh`` (:func:`mcia.sharding.make_mesh`), the environment axis — environment states,
observations, the per-environment keys and each step's transitions — is split over its devices
and the parameters and optimiser state are replicated; the results are the single-device ones.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import chex
import distrax
import jax
import jax.numpy as jnp
import optax
from flax.training.train_state import TrainState
from jax.sharding import Mesh

from mcia import sharding
from mcia.planner.network import Planner, PlannerConfig


@dataclasses.dataclass(frozen=True)
class PPOConfig:
    """PPO settings. The defaults are the measured ones (docs/DECISIONS.md): at lr 1e-3 and
    entropy 0.01 the planner's entropy stayed at ln 10 and it lost to random re-grouping."""

    # environments (scenes: 2 x 16 characters = 8 units, agents) stepped in parallel (split over the devices)
    num_envs: int = dataclasses.field(default=2, metadata={"flag": "envs", "aliases": ("num-envs",)})
    rollout_steps: int = 6  # environment steps per update and environment
    num_updates: int = 120  # PPO updates (each: rollout, GAE, epochs); the main job's ~10 min of training
    update_epochs: int = 4  # epochs over each rollout
    num_minibatches: int = 2  # minibatches per epoch
    lr: float = 3e-3  # Adam learning rate
    anneal_lr: bool = True  # linear decay of the learning rate to 0 over the updates
    gamma: float = 0.9  # discount factor
    gae_lambda: float = 0.95  # GAE lambda
    clip_eps: float = 0.2  # PPO clipping range of the probability ratio
    ent_coef: float = 0.003  # entropy bonus
    vf_coef: float = 0.5  # weight of the value loss
    max_grad_norm: float = 0.5  # global gradient-norm clip
    hidden: int = 64  # planner network width
    layers: int = 2  # planner network depth

    def __post_init__(self):
        if min(self.num_envs, self.rollout_steps, self.num_minibatches) < 1:
            raise ValueError(f"num_envs, rollout_steps and num_minibatches must be >= 1, got {self.num_envs}, "
                             f"{self.rollout_steps}, {self.num_minibatches}")

    def batch_size(self, agents: int = 1) -> int:
        """Agent-steps per update: rollout steps x environments x agents per environment."""
        return self.rollout_steps * self.num_envs * agents


class Transition(NamedTuple):
    done: jax.Array  # [..., agents]: the environment's done, broadcast over its agents
    action: jax.Array
    value: jax.Array
    reward: jax.Array
    log_prob: jax.Array
    obs: Any
    info: Any


class RunnerState(NamedTuple):
    train_state: TrainState
    env_state: Any
    obs: Any
    key: jax.Array
    update: jax.Array


def gae(values: jax.Array, rewards: jax.Array, dones: jax.Array, last_value: jax.Array,
        gamma: float, lam: float) -> tuple[jax.Array, jax.Array]:
    """Generalised advantage estimation by a reverse ``lax.scan`` over time.

    values, rewards, dones ``[T, ...]`` (``dones[t]``: the episode ended with step t),
    last_value ``[...]`` (value of the observation after the last step). -> (advantages,
    returns) ``[T, ...]``."""
    chex.assert_equal_shape([values, rewards, dones])

    def body(carry, x):
        next_adv, next_value = carry
        value, reward, done = x
        not_done = 1.0 - done.astype(jnp.float32)
        delta = reward + gamma * next_value * not_done - value
        adv = delta + gamma * lam * not_done * next_adv
        return (adv, value), adv

    _, adv = jax.lax.scan(body, (jnp.zeros_like(last_value), last_value), (values, rewards, dones), reverse=True)
    return adv, adv + values


def ppo_loss(params, apply_fn, batch: Transition, advantages: jax.Array, targets: jax.Array, config: PPOConfig):
    """Clipped surrogate + clipped value loss - entropy bonus. -> (total, (value, actor, entropy))."""
    pi, value = jax.vmap(lambda o: apply_fn(params, o))(batch.obs)
    log_prob = pi.log_prob(batch.action)
    value_clipped = batch.value + jnp.clip(value - batch.value, -config.clip_eps, config.clip_eps)
    value_loss = 0.5 * jnp.maximum((value - targets) ** 2, (value_clipped - targets) ** 2).mean()
    ratio = jnp.exp(log_prob - batch.log_prob)
    adv = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    actor = -jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - config.clip_eps, 1.0 + config.clip_eps) * adv).mean()
    entropy = pi.entropy().mean()
    total = actor + config.vf_coef * value_loss - config.ent_coef * entropy
    return total, (value_loss, actor, entropy)


def make_network(config: PPOConfig) -> Planner:
    return Planner(PlannerConfig(hidden=config.hidden, layers=config.layers))


def shard_runner(runner: RunnerState, mesh: Mesh | None) -> RunnerState:
    """Inside ``jit``: the runner laid out over ``mesh``, environment states and observations
    split on their environment axis ``[num_envs, ...]``, the rest (train state, key, update
    count) replicated. A no-op without a mesh or with one device."""
    return RunnerState(sharding.constrain_replicated(runner.train_state, mesh),
                       sharding.constrain_batch(runner.env_state, mesh), sharding.constrain_batch(runner.obs, mesh),
                       sharding.constrain_replicated(runner.key, mesh),
                       sharding.constrain_replicated(runner.update, mesh))


def place_runner(runner: RunnerState, mesh: Mesh | None) -> RunnerState:
    """Outside ``jit``: a runner of host arrays (a loaded checkpoint) placed as
    :func:`shard_runner` lays it out. Unchanged without a mesh."""
    if mesh is None:
        return runner
    return RunnerState(sharding.replicate(runner.train_state, mesh), sharding.shard_batch(runner.env_state, mesh),
                       sharding.shard_batch(runner.obs, mesh), sharding.replicate(runner.key, mesh),
                       sharding.replicate(runner.update, mesh))


def _epoch(carry, batch, apply_fn, config: PPOConfig):
    """One epoch over a rollout ``batch = (traj, advantages, targets)`` (leading ``[T, E]`` or
    ``[T, E, U]``, as ``advantages``): shuffled minibatches, one gradient step each.
    -> ((train state, key), losses [M, 4])."""
    ts, key = carry
    key, k_perm = jax.random.split(key)
    lead = batch[1].ndim
    size = batch[1].size
    flat = jax.tree_util.tree_map(lambda x: x.reshape((size,) + x.shape[lead:]), batch)
    perm = jax.random.permutation(k_perm, size)
    shape = (config.num_minibatches, size // config.num_minibatches)
    shuffled = jax.tree_util.tree_map(lambda x: x[perm].reshape(shape + x.shape[1:]), flat)

    def minibatch_step(ts, mb):
        t, adv, tgt = mb
        (loss, aux), grads = jax.value_and_grad(ppo_loss, has_aux=True)(ts.params, apply_fn, t, adv, tgt, config)
        return ts.apply_gradients(grads=grads), (loss, *aux)

    ts, losses = jax.lax.scan(minibatch_step, ts, shuffled)
    return (ts, key), losses


def update_metrics(traj: Transition, losses, update: jax.Array) -> dict:
    """An update's metrics: every entry of the environment's ``info`` averaged over the steps
    (``episode_*`` entries over the steps that ended an episode; not ``actions``, indices whose
    mean means nothing), rewards, losses, entropy."""
    done = traj.done.reshape(traj.done.shape[:2] + (-1,))[..., 0].astype(jnp.float32)  # [T, E] per environment
    finished = jnp.maximum(done.sum(), 1.0)
    info = {k: (jnp.sum(v * done) / finished if k.startswith("episode_") else v.mean()) for k, v in traj.info.items()
            if k != "actions"}
    names = ("loss", "value_loss", "actor_loss", "entropy")
    return {"update": update, "mean_reward": traj.reward.mean(), **info, "episodes": done.sum(),
            **{name: losses[i].mean() for i, name in enumerate(names)}}


def make_train(config: PPOConfig, env, env_params, mesh: Mesh | None = None):
    """-> an object with pure ``init``, ``update``, ``train_chunk`` and ``train``.

    mesh: optional device mesh over which the ``num_envs`` environments are split (ValueError
    unless ``num_envs`` is a multiple of its device count); None or one device: unsharded.
    """
    sharding.check_divisible(config.num_envs, mesh, "num_envs")
    by_env = lambda tree: sharding.constrain_batch(tree, mesh)  # noqa: E731
    network = make_network(config)
    agent_shape = agents_of(env)
    agents = math.prod(agent_shape)
    if config.batch_size(agents) % config.num_minibatches:
        raise ValueError(f"rollout_steps x num_envs x agents ({config.batch_size(agents)}) must be divisible by "
                         f"num_minibatches ({config.num_minibatches})")
    apply = batched_apply(network, len(agent_shape) + 1)

    def lr_schedule(count):
        total = config.num_updates * config.update_epochs * config.num_minibatches
        frac = 1.0 - jnp.minimum(count, total) / total
        return config.lr * frac if config.anneal_lr else config.lr

    def init(key: jax.Array) -> RunnerState:
        k_net, k_env, k_run = jax.random.split(key, 3)
        env_keys = by_env(jax.random.split(k_env, config.num_envs))
        obs, env_state = jax.vmap(env.reset, in_axes=(0, None))(env_keys, env_params)
        one_unit = jax.tree_util.tree_map(lambda x: x.reshape((-1,) + x.shape[1 + len(agent_shape):])[0], obs)
        params = network.init(k_net, one_unit)
        tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(lr_schedule, eps=1e-5))
        ts = TrainState.create(apply_fn=network.apply, params=params, tx=tx)
        return shard_runner(RunnerState(ts, env_state, obs, k_run, jnp.int32(0)), mesh)

    def env_step(runner: RunnerState, _):
        ts, env_state, obs, key, n = runner
        key, k_act, k_env = jax.random.split(key, 3)
        logits, value = apply(ts.params, obs)
        pi = distrax.Categorical(logits=logits)
        action = pi.sample(seed=k_act)
        log_prob = pi.log_prob(action)
        obs2, env_state, reward, done, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            by_env(jax.random.split(k_env, config.num_envs)), env_state, action, env_params)
        done = jnp.broadcast_to(done.reshape(done.shape + (1,) * len(agent_shape)), reward.shape)
        transition = by_env(Transition(done, action, value, reward, log_prob, obs, info))
        return RunnerState(ts, by_env(env_state), by_env(obs2), key, n), transition

    def update(runner: RunnerState, _=None):
        runner, traj = jax.lax.scan(env_step, runner, None, config.rollout_steps)
        _, last_value = apply(runner.train_state.params, runner.obs)
        advantages, targets = gae(traj.value, traj.reward, traj.done, last_value, config.gamma, config.gae_lambda)

        batch = (traj._replace(info={}), advantages, targets)  # info (per environment) only feeds the metrics
        epoch = lambda carry, _: _epoch(carry, batch, network.apply, config)  # noqa: E731
        (ts, key), losses = jax.lax.scan(epoch, (runner.train_state, runner.key), None, config.update_epochs)
        metrics = update_metrics(traj, losses, runner.update + 1)
        # The same layout in as out, so that chunk after chunk reuses one compiled program.
        return shard_runner(RunnerState(ts, runner.env_state, runner.obs, key, runner.update + 1), mesh), metrics

    def train_chunk(runner: RunnerState, updates: int):
        return jax.lax.scan(update, runner, None, updates)

    def train(key: jax.Array):
        return train_chunk(init(key), config.num_updates)

    return _Train(init, update, train_chunk, train, network)


def agents_of(env) -> tuple[int, ...]:
    """The agent axes of one environment's action and reward: ``()`` for one agent, ``(U,)``
    for a scene of ``U`` units."""
    return tuple(getattr(env, "action_shape", ()))


def batched_apply(network: Planner, dims: int):
    """``(params, obs) -> (logits, value)`` of ``network`` over ``dims`` leading batch axes of
    ``obs`` (environments, then agents)."""
    def one(params, obs):
        pi, value = network.apply(params, obs)
        return pi.logits, value

    f = one
    for _ in range(dims):
        f = jax.vmap(f, in_axes=(None, 0))
    return f


class _Train(NamedTuple):
    init: Any
    update: Any
    train_chunk: Any
    train: Any
    network: Planner


def evaluate(policy, env, env_params, key: jax.Array, episodes: int, episode_clips: int | None = None):
    """Undiscounted returns of ``policy(key, obs) -> action`` (one unit's) over ``episodes``
    episodes run in parallel (one vmapped, scanned program), and what the policy did. In an
    environment of ``U`` agents the policy acts for each unit and an episode's return is the sum
    over clips of the units' mean reward (a unit's return, comparable across scene sizes).

    -> (returns ``[episodes]``, actions ``[clips, episodes, *action_shape]`` as the environment
    carried them out (a unit out of reach keeps its grouping whatever the policy chose), changed
    (same shape): 1 where the action changed someone's partner, a re-grouping, 0 where everyone
    kept theirs)."""
    k_reset, k_run = jax.random.split(key)
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(k_reset, episodes), env_params)
    agent_shape = agents_of(env)
    act = policy
    for n in reversed(agent_shape):  # one key per agent
        act = (lambda f, n: lambda k, o: jax.vmap(f)(jax.random.split(k, n), o))(act, n)

    def step(carry, k):
        obs, state, total = carry
        k_pol, k_env = jax.random.split(k)
        action = jax.vmap(act)(jax.random.split(k_pol, episodes), obs)
        obs, state, reward, _, info = jax.vmap(env.step, in_axes=(0, 0, 0, None))(
            jax.random.split(k_env, episodes), state, action, env_params)
        changed = (info["transitions"] > 0).astype(jnp.float32)
        return (obs, state, total + reward.reshape(episodes, -1).mean(axis=1)), (info["actions"], changed)

    clips = env.config.episode_clips if episode_clips is None else episode_clips
    (_, _, total), (actions, changed) = jax.lax.scan(step, (obs, state, jnp.zeros(episodes)),
                                                     jax.random.split(k_run, clips))
    return total, actions, changed
