"""How much of the planner's reward does its action explain? A measurement before training.

    python -m experiments.reward_variance [--states 32] [--keys 4] [--out out/reward_variance]

For ``states`` environment states (reset scenes of the planning environment, each advanced by
one random re-grouping so that partners and histories differ), every one of the 10 re-groupings
is generated with ``keys`` generation keys. Each (state, action, key) gives the seam energy ``D``
of r_smooth (eq. 14) on the output motion (after seam blending) and on the motion as the model
made it (``D_raw``, before blending), and the foot skating of the new clip. For each quantity the
total sum of squares over all samples splits exactly into

    SS_total = SS_state + SS_action|state + SS_key       (one-way nested decomposition)

(between states; between the actions' means within a state; between keys within a state and
action): the share ``SS_action|state / SS_total`` is what a planner can act on, the share of the
keys is noise it cannot. ``log D`` is decomposed as well (D is heavy-tailed). Writes
``reward_variance.json`` and prints it, last, as one JSON line. The samples are saved after every
state (``reward_samples.npz``): run the same command again to continue.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mcia import representation as rep
from mcia.cli import parse_config, run_main
from mcia.diffusion import pretrained
from mcia.evaluation import motion_metrics as mm
from mcia.interaction import env as E
from mcia.interaction import groups as G
from mcia.interaction.space import for_model


@dataclasses.dataclass(frozen=True)
class RewardVarianceConfig:
    out: str = "out/reward_variance"  # output directory
    model: str = str(pretrained.DEFAULT_MODEL_PATH)  # the two-character model
    states: int = 32  # environment states
    keys: int = 4  # generation keys per (state, action)
    env: E.EnvConfig = E.EnvConfig()
    seed: int = 0  # PRNG seed (states, keys)

    def __post_init__(self):
        if self.states < 2 or self.keys < 2:
            raise ValueError(f"--states and --keys must be at least 2, got {self.states}, {self.keys}")


def variance_shares(values: np.ndarray) -> dict:
    """Nested decomposition of ``values [S, A, K]`` (states, actions, keys): the shares of the
    total sum of squares between states, between actions within a state, and between keys within
    a (state, action). The three shares add up to 1."""
    v = np.asarray(values, np.float64)
    if v.ndim != 3 or min(v.shape) < 2:
        raise ValueError(f"variance_shares: values must be [states, actions, keys] with each >= 2, got {v.shape}")
    grand = v.mean()
    state_mean = v.mean(axis=(1, 2), keepdims=True)
    cell_mean = v.mean(axis=2, keepdims=True)
    total = np.sum((v - grand) ** 2)
    parts = {"state": np.sum((state_mean - grand) ** 2) * v.shape[1] * v.shape[2],
             "action_given_state": np.sum((cell_mean - state_mean) ** 2) * v.shape[2],
             "key": np.sum((v - cell_mean) ** 2)}
    return {k: float(x / total) if total > 0 else 0.0 for k, x in parts.items()}


def _resume(samples: Path, config: RewardVarianceConfig):
    """The samples measured so far (rerun the same command to continue): -> (D, D_raw, foot
    skating ``[states, 10, keys]``, states done)."""
    shape = (config.states, G.NUM_ACTIONS, config.keys)
    if not samples.exists():
        return (*(np.zeros(shape) for _ in range(3)), 0)
    with np.load(samples) as z:
        if str(z["config"]) != json.dumps(dataclasses.asdict(config)):
            raise ValueError(f"{samples}: samples of another configuration; use another --out")
        print(f"resuming from {samples} at state {int(z['done'])}")
        return z["D"], z["D_raw"], z["foot_skating"], int(z["done"])


def main(argv: list[str] | None = None) -> dict:
    config = parse_config(RewardVarianceConfig, argv, description=__doc__)
    t0 = time.time()
    model = pretrained.load_model(config.model)
    config = dataclasses.replace(config, env=dataclasses.replace(
        config.env, space=for_model(model, config.env.space, config.model)))
    env = E.InteractionEnv(config.env)
    key = jax.random.PRNGKey(config.seed)
    params = E.make_params(env, model.net(), jax.random.fold_in(key, 77), jax.random.fold_in(key, 78))
    k_reset, k_first, k_gen = jax.random.split(jax.random.fold_in(key, 1), 3)
    _, states = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(jax.random.split(k_reset, config.states), params)
    first = jax.random.randint(k_first, (config.states,), 0, G.NUM_ACTIONS)
    step = jax.jit(jax.vmap(env.step_env, in_axes=(0, None, 0, None)))
    _, states, _, _, _ = jax.jit(jax.vmap(env.step_env, in_axes=(0, 0, 0, None)))(
        jax.random.split(k_first, config.states), states, first, params)
    actions = jnp.repeat(jnp.arange(G.NUM_ACTIONS), config.keys)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    samples = out / "reward_samples.npz"
    d, d_raw, skate, done = _resume(samples, config)
    h = env.space.observed
    for s in range(done, config.states):
        state = jax.tree_util.tree_map(lambda x: x[s], states)
        keys = jax.random.split(jax.random.fold_in(k_gen, s), len(actions))
        _, new, _, _, info = step(keys, state, actions, params)
        shape = (G.NUM_ACTIONS, config.keys)
        d[s], d_raw[s] = np.asarray(info["seam_jerk"]).reshape(shape), np.asarray(info["seam_jerk_raw"]).reshape(shape)
        pos = rep.features_to_positions(new.window[:, :, h - 1:])  # the generated frames and the one before
        skate[s] = np.asarray(jnp.mean(mm.foot_skating(pos), axis=-1)).reshape(shape)
        np.savez(samples, D=d, D_raw=d_raw, foot_skating=skate, done=s + 1, config=json.dumps(dataclasses.asdict(config)))
        print(f"state {s + 1}/{config.states}: median D {np.median(d[s]):.1f}, D_raw {np.median(d_raw[s]):.1f} "
              f"({time.time() - t0:.0f} s)", flush=True)
    sigma2, sigma2_raw = float(params.smooth_sigma2), float(np.median(d_raw))
    result = {
        "states": config.states, "actions": G.NUM_ACTIONS, "keys": config.keys,
        "ddim_steps": env.space.sampler.num_steps, "seam_blend": env.space.seam_blend,
        "smooth_sigma2": sigma2, "smooth_sigma2_raw_median": sigma2_raw,
        "median_D": float(np.median(d)), "median_D_raw": float(np.median(d_raw)),
        "shares": {
            "r_smooth (blended, as trained)": variance_shares(np.exp(-d / sigma2)),
            "r_smooth_raw (sigma^2 = median D_raw)": variance_shares(np.exp(-d_raw / sigma2_raw)),
            "log D": variance_shares(np.log(d)), "log D_raw": variance_shares(np.log(d_raw)),
            "foot_skating": variance_shares(skate),
        },
        "action_means": {
            "r_smooth": np.exp(-d / sigma2).mean(axis=(0, 2)).round(4).tolist(),
            "r_smooth_raw": np.exp(-d_raw / sigma2_raw).mean(axis=(0, 2)).round(4).tolist(),
            "foot_skating": skate.mean(axis=(0, 2)).round(5).tolist(),
        },
        "seconds": round(time.time() - t0, 1),
    }
    (out / "reward_variance.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    run_main(main)
