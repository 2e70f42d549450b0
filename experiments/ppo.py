"""Train the transition planner with PPO on the interaction space (the main job).

    python -m experiments.ppo [--out runs/ppo] [--num-updates 32] [--model PATH] [--devices N] ...

Built-in defaults: the shipped two-character model, no files needed. Shows progress, writes a
checkpoint after every chunk of updates (run the same command again to resume), the planner
(``planner.msgpack``), ``learning_curve.csv`` and ``.png``, and prints, last, one JSON line with
``learned_return`` (greedy planner), ``learned_sampled_return`` (planner sampled), ``random_return``,
``keep_partners_return`` (mean and ``*_stderr`` over
``eval_episodes`` episodes on seeds never used in training), ``train_seconds`` and
``compile_seconds``.

The environments are split over ``--devices`` devices (0: all of ``jax.devices()``, every host's
when ``jax.distributed`` was started from the environment, see ``mcia.sharding``); ``num_envs``
must be a multiple of the device count. A run may resume on another device count. With several
hosts, every host runs the same command with the same ``--out`` on a shared filesystem; process 0
writes the files.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mcia import checkpoint, sharding
from mcia.cli import parse_config, run_main
from mcia.diffusion import pretrained
from mcia.diffusion.sampler import SamplerConfig
from mcia.interaction import env as E
from mcia.interaction import groups as G
from mcia.interaction.space import SpaceConfig, net_from_model
from mcia.planner import ppo

EVAL_SEED_OFFSET = 1_000_003  # evaluation keys come from here, far from any training seed
# What a resumed run may change: how long it trains, its evaluation, where it lives, on how many
# devices (sharding moves the values, it does not change them).
RESUMABLE_FIELDS = ("num_updates", "eval_episodes", "out", "devices")


@dataclasses.dataclass(frozen=True)
class MainConfig:
    out: str = "runs/ppo"
    model: str = str(pretrained.DEFAULT_MODEL_PATH)
    seed: int = 0
    # PPO
    num_envs: int = 8
    num_steps: int = 6
    num_updates: int = 40
    update_epochs: int = 4
    num_minibatches: int = 2
    lr: float = 3e-3
    gamma: float = 0.9
    ent_coef: float = 0.003
    hidden: int = 64
    chunk: int = 2  # updates per compiled call (progress and checkpoints in between)
    # environment
    episode_clips: int = 6
    novelty_window: int = 3
    pair_distance: float = 1.5
    ddim_steps: int = 8
    guidance_scale: float = 10.0
    acc_weight: float = 0.0
    tau: float = 1.0
    bank_size: int = 32
    matchings_only: bool = False
    # evaluation
    eval_episodes: int = 64
    # devices the environments are split over (0: all available)
    devices: int = 0


def make_env(config: MainConfig, model):
    apply, net = net_from_model(model)
    space = SpaceConfig(tau=config.tau, guidance_scale=config.guidance_scale, acc_weight=config.acc_weight,
                        sampler=SamplerConfig(num_steps=config.ddim_steps))
    env = E.InteractionEnv(apply, space)
    bank = E.generate_bank(apply, net, jax.random.PRNGKey(config.seed + 77), config.bank_size, space)
    params = E.EnvParams(net=net, bank=bank, smooth_sigma2=jnp.float32(1.0),
                         pair_distance=jnp.float32(config.pair_distance), episode_clips=config.episode_clips,
                         novelty_window=config.novelty_window, matchings_only=config.matchings_only)
    sigma2 = E.calibrate_smooth_sigma2(env, params, jax.random.PRNGKey(config.seed + 78))
    return env, params.replace(smooth_sigma2=jnp.float32(sigma2))


def ppo_config(config: MainConfig) -> ppo.PPOConfig:
    return ppo.PPOConfig(num_envs=config.num_envs, num_steps=config.num_steps, num_updates=config.num_updates,
                         update_epochs=config.update_epochs, num_minibatches=config.num_minibatches, lr=config.lr,
                         gamma=config.gamma, ent_coef=config.ent_coef, hidden=config.hidden)


def keep_action(obs: E.Observation) -> jax.Array:
    """The re-grouping that keeps everyone's partner, from the observation's partner matrix."""
    partner = jnp.where(obs.partner.sum(axis=1) > 0, jnp.argmax(obs.partner, axis=1), -1)
    return jnp.argmax((jnp.asarray(G.PARTNER) == partner[None]).all(axis=1)).astype(jnp.int32)


def write_curve(rows: list[dict], out: Path) -> None:
    if not rows:
        return
    with open(out / "learning_curve.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    x = [r["env_steps"] for r in rows]
    for key, label in (("mean_reward", "mean reward"), ("r_smooth", "r_smooth"), ("r_div", "r_div")):
        ax.plot(x, [r[key] for r in rows], label=label)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("per-step reward")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "learning_curve.png", dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    from tqdm import tqdm

    config = parse_config(MainConfig, argv, description=__doc__)
    if config.num_updates < 1 or config.chunk < 1:
        raise ValueError("--num-updates and --chunk must be at least 1")
    if config.devices < 0:
        raise ValueError(f"--devices must be 0 (all available) or a device count, got {config.devices}")
    sharding.maybe_initialize_distributed()  # before anything else touches the devices
    mesh = sharding.make_mesh(config.devices or None)
    sharding.check_divisible(config.num_envs, mesh, "--num-envs")
    model = pretrained.load_model(config.model)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    env, env_params = make_env(config, model)
    pc = ppo_config(config)
    trainer = ppo.make_train(pc, env, env_params, mesh=mesh)
    init = jax.jit(trainer.init)
    runner = init(jax.random.PRNGKey(config.seed))
    ckpt = out / "checkpoint.msgpack"
    rows: list[dict] = []
    if ckpt.exists():
        runner, meta = checkpoint.load(ckpt, runner)
        same_run = lambda c: {k: v for k, v in c.items() if k not in RESUMABLE_FIELDS}  # noqa: E731
        if same_run(meta.get("config", {})) != same_run(dataclasses.asdict(config)):
            raise ValueError(f"{ckpt}: checkpoint of another configuration; use another --out")
        rows = meta["rows"]
        runner = ppo.place_runner(runner, mesh)  # host arrays back onto the mesh
        print(f"resuming from {ckpt} at update {int(runner.update)}")
    chunk = jax.jit(trainer.train_chunk, static_argnums=1)
    done = int(runner.update)
    t_start = time.time()
    chunk_seconds: list[float] = []
    bar = tqdm(total=config.num_updates, initial=done, desc="ppo", dynamic_ncols=True)
    while done < config.num_updates:
        n = min(config.chunk, config.num_updates - done)
        t0 = time.time()
        runner, metrics = chunk(runner, n)
        jax.block_until_ready(metrics)
        chunk_seconds.append((time.time() - t0) / n)  # per update
        metrics = jax.tree_util.tree_map(np.asarray, metrics)
        for i in range(n):
            row = {k: float(v[i]) for k, v in metrics.items()}
            row["env_steps"] = int(row["update"]) * pc.num_envs * pc.num_steps
            rows.append(row)
        done = int(runner.update)
        bar.update(n)
        bar.set_postfix(reward=f"{rows[-1]['mean_reward']:.3f}", r_div=f"{rows[-1]['r_div']:.2f}",
                        r_smooth=f"{rows[-1]['r_smooth']:.3f}")
        host_runner = sharding.to_host(runner)  # every process takes part (a gather across hosts)
        if sharding.is_main_process():  # one writer: --out is shared by all hosts
            checkpoint.save(ckpt, host_runner, {"config": dataclasses.asdict(config), "rows": rows})
            write_curve(rows, out)
    bar.close()
    # The first chunk compiles: its excess over the later chunks' per-update time is compilation.
    steady = float(np.median(chunk_seconds[1:])) if len(chunk_seconds) > 1 else 0.0
    first_n = min(config.chunk, config.num_updates)
    compile_seconds = max(0.0, chunk_seconds[0] * first_n - steady * first_n) if chunk_seconds else 0.0
    train_seconds = (time.time() - t_start) - compile_seconds
    planner_meta = {"kind": "planner", "planner": {"hidden": pc.hidden, "layers": pc.layers},
                    "smooth_sigma2": float(env_params.smooth_sigma2),
                    "episode_clips": config.episode_clips, "novelty_window": config.novelty_window,
                    "matchings_only": config.matchings_only, "config": dataclasses.asdict(config),
                    "model_step": model.meta.get("step")}
    host_params = sharding.to_host(runner.train_state.params)
    if sharding.is_main_process():
        checkpoint.save(out / "planner.msgpack", {"params": host_params}, planner_meta)

    # Evaluation on keys never used in training: one compiled program, the policy chosen by index.
    network = trainer.network
    params = runner.train_state.params

    def policy(index, key, obs):
        pi, _ = network.apply(params, obs)
        n_actions = G.NUM_MATCHINGS if config.matchings_only else G.NUM_ACTIONS
        return jax.lax.switch(index, [lambda: pi.mode().astype(jnp.int32),
                                      lambda: jax.random.randint(key, (), 0, n_actions),
                                      lambda: keep_action(obs),
                                      lambda: pi.sample(seed=key).astype(jnp.int32)])

    @jax.jit
    def evaluate(index, key):
        return ppo.evaluate(lambda k, o: policy(index, k, o), env, env_params, key, config.eval_episodes,
                            config.episode_clips)

    eval_key = jax.random.PRNGKey(config.seed + EVAL_SEED_OFFSET)
    result = {}
    t_eval = time.time()
    for index, name in enumerate(("learned", "random", "keep_partners", "learned_sampled")):
        returns = np.asarray(evaluate(index, eval_key))
        result[f"{name}_return"] = float(returns.mean())
        result[f"{name}_return_stderr"] = float(returns.std(ddof=1) / np.sqrt(len(returns)))
    result.update(
        eval_episodes=config.eval_episodes,
        smooth_sigma2=float(env_params.smooth_sigma2),
        data_seam_jerk_energy=model.meta.get("data_seam_jerk_energy"),
        eval_seconds=round(time.time() - t_eval, 1),
        train_seconds=round(train_seconds, 1),
        compile_seconds=round(compile_seconds, 1),
        env_steps=int(rows[-1]["env_steps"]) if rows else 0,
        learned_beats_random_by_2_stderr=bool(
            result["learned_return"] - result["random_return"]
            > 2 * np.hypot(result["learned_return_stderr"], result["random_return_stderr"])),
        seconds_per_update=round(steady, 2),
        total_seconds=round(time.time() - t_start, 1),
    )
    if sharding.is_main_process():
        (out / "result.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    run_main(main)
