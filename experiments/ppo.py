"""Train the transition planner with PPO on the interaction space (the main job).

    python -m experiments.ppo [--out runs/ppo] [--num-updates 120] [--model PATH] [--devices N] ...

The planner trains in the world Table 1 judges it in (``mcia.interaction.env.SceneEnv``): scenes of
``--scene-characters`` (16) characters started on the evaluation's grid, units formed by distance and
re-formed every clip, neighbours kept apart by the guidance; every unit is an agent of the one
planner. Every setting of ``PPOConfig`` (``--lr``, ``--envs``: scenes, ``--rollout-steps``, ...), of
the environment (``--scene-characters``, ``--episode-clips``, ``--spacing``, ...) and of its interaction space (``--ddim-steps``,
``--tau``, ``--guidance-scale``, ``--seam-blend``, ``--order``, ...) is a flag; ``--help`` lists them.
The reward per unit is r_smooth + r_div, the novelty earned only by leaving a partnership that
lasted (``--novelty partners --div-tenure 3``, the defaults; ``--novelty grouping --div-tenure 1``
is the paper's eq. 15 as written, ``mcia.interaction.env.PAPER_REWARD``). The planner chooses from
``--actions`` (``partnered``, the default: in a unit of four real dancers the three matchings, so
nobody dances beside a virtual partner while a real one is there; ``all``: the paper's ten).

Built-in defaults: the shipped two-character model, no files needed. Shows progress, writes a
checkpoint after every chunk of updates (run the same command again to resume), the planner
(``planner.msgpack``), ``learning_curve.csv`` and ``.png``, and prints, last, one JSON line with
``learned_return`` (greedy planner), ``learned_sampled_return`` (planner sampled), ``random_return``,
``keep_partners_return``, ``hold_then_repair_return`` (a hand-made rule: keep partners
``max(--div-tenure, 2)`` clips, then change to the least-met matching; what the reward pays a
simple "dance a while, then change" planner) (mean and ``*_stderr`` over
``eval_episodes`` episodes on seeds never used in training), each policy's ``*_regroup_share``
(the share of its steps that changed someone's partner) and ``*_action_histogram`` (how often it
chose each of the 10 re-groupings), ``train_seconds`` and ``compile_seconds``.

The environments are split over ``--devices`` devices (0: all of ``jax.devices()``, every host's
when ``jax.distributed`` was started from the environment, see ``mcia.sharding``); ``--envs``
must be a multiple of the device count. A run may resume on another device count. With several
hosts, every host runs the same command with the same ``--out`` on a shared filesystem; process 0
writes the files.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from mcia import checkpoint, sharding
from mcia.cli import parse_config, run_main
from mcia.diffusion import pretrained
from mcia.interaction import env as E
from mcia.interaction import groups as G
from mcia.interaction.space import for_model
from mcia.planner import hold_then_repair, keep_action, ppo, rule_hold

EVAL_SEED_OFFSET = 1_000_003  # evaluation keys come from here, far from any training seed
# What a resumed run may change: how long it trains, its evaluation, where it lives, on how many
# devices (sharding moves the values, it does not change them).
RESUMABLE_FIELDS = (("ppo", "num_updates"), ("eval_episodes",), ("out",), ("devices",))
POLICIES = ("learned", "random", "keep_partners", "learned_sampled", "hold_then_repair")


@dataclasses.dataclass(frozen=True)
class MainConfig:
    out: str = "runs/ppo"  # run directory (checkpoint, planner, curve, result); rerun to resume
    model: str = str(pretrained.DEFAULT_MODEL_PATH)  # the two-character model (the built-in salsa one)
    seed: int = 0  # PRNG seed of training (evaluation keys are derived from it)
    ppo: ppo.PPOConfig = ppo.PPOConfig()
    env: E.EnvConfig = E.EnvConfig()
    chunk: int = 2  # updates per compiled call (progress and checkpoints in between)
    eval_episodes: int = 16  # scenes (episodes) per policy in the final evaluation, each of every unit
    devices: int = sharding.devices_field()  # devices the environments are split over (0: all available)

    def __post_init__(self):
        if self.ppo.num_updates < 1 or self.chunk < 1:
            raise ValueError("--num-updates and --chunk must be at least 1")
        if self.devices < 0:
            raise ValueError(f"--devices must be 0 (all available) or a device count, got {self.devices}")


def make_env(config: MainConfig, model) -> tuple[E.SceneEnv, E.EnvParams]:
    """The training world: scenes of ``--scene-characters`` characters on the evaluation's grid
    (:class:`E.SceneEnv`), every unit an agent of the shared planner."""
    env = E.SceneEnv(config.env)
    key = jax.random.PRNGKey
    return env, E.make_params(env, model.net(), key(config.seed + 77), key(config.seed + 78))


def write_curve(rows: list[dict], out: Path, actions: str = "all") -> None:
    """``learning_curve.csv`` and ``.png`` of ``rows``; ``actions``: the planner's action set (its
    entropy's ceiling in a full unit is ln of the number of actions it allows there)."""
    if not rows:
        return
    with open(out / "learning_curve.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, ax_h) = plt.subplots(1, 2, figsize=(10, 4))
    x = [r["env_steps"] for r in rows]
    for key, label in (("mean_reward", "mean reward"), ("r_smooth", "r_smooth"), ("r_div", "r_div")):
        ax.plot(x, [r[key] for r in rows], label=label)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("per-step reward")
    ax.grid(alpha=0.3)
    ax.legend()
    # The policy's entropy beside the two fixed policies': uniform random re-grouping (ln 10) and
    # keeping partners (0); and the ceiling of its action set, where that is smaller.
    ax_h.plot(x, [r["entropy"] for r in rows], label="learned (sampled)")
    ax_h.axhline(math.log(G.NUM_ACTIONS), color="grey", ls="--", label=f"random (ln {G.NUM_ACTIONS})")
    allowed = int(np.asarray(G.allowed_actions(actions)).sum())
    if allowed < G.NUM_ACTIONS:
        ax_h.axhline(math.log(allowed), color="grey", ls="-.", label=f"uniform over {actions!r} (ln {allowed})")
    ax_h.axhline(0.0, color="grey", ls=":", label="keep partners")
    ax_h.set_xlabel("environment steps")
    ax_h.set_ylabel("policy entropy (nats)")
    ax_h.grid(alpha=0.3)
    ax_h.legend()
    fig.tight_layout()
    fig.savefig(out / "learning_curve.png", dpi=110)
    plt.close(fig)


def _without(values: dict, paths) -> dict:
    """A config dict with the (nested) ``paths`` removed."""
    out = json.loads(json.dumps(values))
    for path in paths:
        node = out
        for name in path[:-1]:
            node = node.get(name, {})
        node.pop(path[-1], None)
    return out


def resume_or_init(trainer, config: MainConfig, ckpt: Path, mesh):
    """-> (runner, curve rows): the checkpoint's state when ``ckpt`` exists (same configuration
    but for ``RESUMABLE_FIELDS``), else a fresh one."""
    runner = jax.jit(trainer.init)(jax.random.PRNGKey(config.seed))
    if not ckpt.exists():
        return runner, []
    runner, meta = checkpoint.load(ckpt, runner)
    if _without(meta.get("config", {}), RESUMABLE_FIELDS) != _without(dataclasses.asdict(config), RESUMABLE_FIELDS):
        raise ValueError(f"{ckpt}: checkpoint of another configuration; use another --out")
    print(f"resuming from {ckpt} at update {int(runner.update)}")
    return ppo.place_runner(runner, mesh), meta["rows"]  # host arrays back onto the mesh


def curve_rows(metrics: dict, n: int, env_steps_per_update: int) -> list[dict]:
    """One row per update of a chunk's metrics ``{name: [n]}``."""
    rows = []
    for i in range(n):
        row = {k: float(v[i]) for k, v in metrics.items()}
        row["env_steps"] = int(row["update"]) * env_steps_per_update
        rows.append(row)
    return rows


def checkpoint_step(runner, rows: list[dict], config: MainConfig, out: Path) -> None:
    """Write the checkpoint and the learning curve (process 0 only; every process takes part in
    gathering the state)."""
    host_runner = sharding.to_host(runner)
    if sharding.is_main_process():  # one writer: --out is shared by all hosts
        checkpoint.save(out / "checkpoint.msgpack", host_runner, {"config": dataclasses.asdict(config), "rows": rows})
        write_curve(rows, out, config.env.actions)


def train_chunks(trainer, runner, rows: list[dict], config: MainConfig, out: Path, env_shape: tuple[int, ...] = ()):
    """Train to ``num_updates`` in compiled chunks with a progress bar, checkpointing after each;
    a curve row's ``env_steps`` counts unit clips (agent-steps: ``env_shape`` agents per
    environment step). -> (runner, rows, seconds per update of each chunk)."""
    from tqdm import tqdm

    pc = config.ppo
    chunk = jax.jit(trainer.train_chunk, static_argnums=1)
    done = int(runner.update)
    chunk_seconds: list[float] = []
    bar = tqdm(total=pc.num_updates, initial=done, desc="ppo", dynamic_ncols=True)
    while done < pc.num_updates:
        n = min(config.chunk, pc.num_updates - done)
        t0 = time.time()
        runner, metrics = chunk(runner, n)
        jax.block_until_ready(metrics)
        chunk_seconds.append((time.time() - t0) / n)  # per update
        rows += curve_rows(jax.tree_util.tree_map(np.asarray, metrics), n, pc.batch_size(math.prod(env_shape)))
        done = int(runner.update)
        bar.update(n)
        bar.set_postfix(reward=f"{rows[-1]['mean_reward']:.3f}", r_div=f"{rows[-1]['r_div']:.2f}",
                        r_smooth=f"{rows[-1]['r_smooth']:.3f}")
        checkpoint_step(runner, rows, config, out)
    bar.close()
    return runner, rows, chunk_seconds


def save_planner(runner, env_params, config: MainConfig, model, out: Path) -> None:
    planner_meta = {"kind": "planner", "planner": {"hidden": config.ppo.hidden, "layers": config.ppo.layers},
                    "smooth_sigma2": float(env_params.smooth_sigma2),
                    "episode_clips": config.env.episode_clips, "novelty_window": config.env.novelty_window,
                    "actions": config.env.actions, "reach_m": config.env.reach_m, "config": dataclasses.asdict(config),
                    "model_step": model.meta.get("step")}
    host_params = sharding.to_host(runner.train_state.params)
    if sharding.is_main_process():
        checkpoint.save(out / "planner.msgpack", {"params": host_params}, planner_meta)


def evaluate_policies(network, params, env, env_params, config: MainConfig) -> dict:
    """Mean return and its standard error of each of ``POLICIES`` over ``eval_episodes`` episodes
    on keys never used in training: one compiled program, the policy chosen by index."""
    def policy(index, key, obs):
        pi, _ = network.apply(params, obs)
        return jax.lax.switch(index, [lambda: pi.mode().astype(jnp.int32),
                                      lambda: jax.random.randint(key, (), 0, G.NUM_ACTIONS),
                                      lambda: keep_action(obs),
                                      lambda: pi.sample(seed=key).astype(jnp.int32),
                                      lambda: hold_then_repair(obs, rule_hold(config.env.div_tenure))])

    @jax.jit
    def evaluate(index, key):
        return ppo.evaluate(lambda k, o: policy(index, k, o), env, env_params, key, config.eval_episodes)

    eval_key = jax.random.PRNGKey(config.seed + EVAL_SEED_OFFSET)
    result = {}
    for index, name in enumerate(POLICIES):
        returns, actions, changed = (np.asarray(x) for x in evaluate(index, eval_key))
        result[f"{name}_return"] = float(returns.mean())
        result[f"{name}_return_stderr"] = float(returns.std(ddof=1) / np.sqrt(len(returns)))
        result[f"{name}_regroup_share"] = round(float(changed.mean()), 4)  # steps that changed a partner
        result[f"{name}_action_histogram"] = np.bincount(actions.reshape(-1), minlength=G.NUM_ACTIONS).tolist()
    result["learned_beats_random_by_2_stderr"] = bool(
        result["learned_return"] - result["random_return"]
        > 2 * np.hypot(result["learned_return_stderr"], result["random_return_stderr"]))
    return result


def compile_and_train_seconds(chunk_seconds: list[float], config: MainConfig, total: float) -> tuple[float, float, float]:
    """The first chunk compiles: its excess over the later chunks' per-update time is compilation.
    -> (compile seconds, train seconds, steady seconds per update)."""
    steady = float(np.median(chunk_seconds[1:])) if len(chunk_seconds) > 1 else 0.0
    first_n = min(config.chunk, config.ppo.num_updates)
    compile_seconds = max(0.0, chunk_seconds[0] * first_n - steady * first_n) if chunk_seconds else 0.0
    return compile_seconds, total - compile_seconds, steady


def main(argv: list[str] | None = None) -> dict:
    config = parse_config(MainConfig, argv, description=__doc__)
    sharding.maybe_initialize_distributed()  # before anything else touches the devices
    mesh = sharding.make_mesh(config.devices or None)
    sharding.check_divisible(config.ppo.num_envs, mesh, "--envs")
    model = pretrained.load_model(config.model)
    config = dataclasses.replace(config, env=dataclasses.replace(
        config.env, space=for_model(model, config.env.space, config.model)))
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    env, env_params = make_env(config, model)
    trainer = ppo.make_train(config.ppo, env, env_params, mesh=mesh)
    runner, rows = resume_or_init(trainer, config, out / "checkpoint.msgpack", mesh)
    t_start = time.time()
    runner, rows, chunk_seconds = train_chunks(trainer, runner, rows, config, out, env.action_shape)
    compile_seconds, train_seconds, steady = compile_and_train_seconds(chunk_seconds, config, time.time() - t_start)
    save_planner(runner, env_params, config, model, out)
    t_eval = time.time()
    result = evaluate_policies(trainer.network, runner.train_state.params, env, env_params, config)
    result.update(
        eval_episodes=config.eval_episodes,
        smooth_sigma2=float(env_params.smooth_sigma2),
        data_seam_jerk_energy=model.meta.get("data_seam_jerk_energy"),
        eval_seconds=round(time.time() - t_eval, 1),
        train_seconds=round(train_seconds, 1),
        compile_seconds=round(compile_seconds, 1),
        env_steps=int(rows[-1]["env_steps"]) if rows else 0,
        seconds_per_update=round(steady, 2),
        total_seconds=round(time.time() - t_start, 1),
    )
    if sharding.is_main_process():
        (out / "result.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    run_main(main)
