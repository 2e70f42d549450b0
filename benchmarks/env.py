"""Speed of the planner's environment and of scene clips on this CPU: the paper's configuration
beside the default one.

    python -m benchmarks.env [--model PATH] [--envs 8] [--characters 16 64] [--ddim-steps 5] [--no-paper]
    XLA_FLAGS=--xla_force_host_platform_device_count=2 python -m benchmarks.env --devices 2

Two interaction spaces run side by side on the same inputs: the paper's configuration
(``space.PAPER_SPACE``: groups one after another, every unit's four group slots computed, 20 DDIM
steps) and ``--space`` (default: ``SpaceConfig()``, what the environment, the evaluation and
generation use). ``--no-paper`` times only the second. ``--devices N`` splits the environments
and a scene's units over N devices (on a CPU: one XLA host device per core, forced as above).

The model: ``--model`` when given; else the built-in one (``pretrained.DEFAULT_MODEL_PATH``)
when installed; else ``--fallback-model`` (``runs/salsa_w256/model.msgpack``, the salsa training
run) when it exists; else the ``DenoiserConfig`` CPU default with random parameters. Which one
ran is printed and recorded.

Environment: ``reset``'s bank is drawn with ``env.generate_bank`` (``--bank`` windows) and
``r_smooth``'s sigma^2 is ``env.data_seam_sigma2`` on a few real windows (the cached duet
dataset; a constant when the data is missing). For each batch size, ``jit(vmap(env.step))`` is
compiled ahead of time (its compile time reported apart), run once to warm up, then timed over
``--timed-steps`` steps under random re-groupings (a step slower than ``LONG_S`` is its own
average: no more are run).

Scene clip: a scene of N characters whose windows are bank windows placed on the start grid
(everyone observed), one ``jit(scene.scene_clip)`` under random re-groupings, compiled ahead,
warmed up and timed the same way.

Rollouts: for each of ``--planners`` (``random``, ``learned`` = the built-in planner, greedy,
``keep``, or a planner checkpoint), ``jit(scene.rollout)`` of ``--rollout-clips`` clips from that
scene, the planner choosing every unit's re-grouping and the units re-formed before each clip as
in ``experiments.generate``: the time a user's scene takes per clip, planner and unit forming
included. A learned planner that re-pairs by matchings needs fewer groups than random
re-groupings (2 per unit, not 2.8 on average), so its clips are cheaper.

Prints, last, one JSON line: for the default space ``env_steps_per_s_<B>`` and ``scene_clip_s_<N>``
(their compile seconds beside), ``realtime_factor_<N>`` (seconds of motion a clip makes per
second of wall time); for the paper's the same keys prefixed ``paper_``; and ``speedup_env_<B>``,
``speedup_scene_<N>`` (paper time / default time); per planner ``rollout_clip_s_<planner>_<N>``
and ``realtime_factor_<planner>_<N>`` (``paper_`` prefixed likewise); the model used and both spaces' settings.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mcia.data.dataset import cache_field, source_field
from mcia.data.skeleton import FPS
from mcia.interaction.space import PAPER_SPACE, SpaceConfig, for_model

LONG_S = 20.0  # a call this slow is timed once: repeating it only costs minutes
SIGMA2_FALLBACK = 1.0e3  # (m/s^2)^2, when no real window is at hand (timings do not depend on it)


@dataclass(frozen=True)
class BenchConfig:
    """Mirrored one to one on the command line."""

    model: str = ""  # a model.msgpack; empty: built-in, else fallback_model, else random
    fallback_model: str = "runs/salsa_w256/model.msgpack"  # used when there is no built-in model
    envs: tuple[int, ...] = (8,)  # environment batch sizes
    characters: tuple[int, ...] = (16, 64)  # scene sizes
    timed_steps: int = 3  # timed environment steps per batch size (after one warm-up step)
    scene_repeats: int = 2  # timed scene clips per size (after one warm-up clip)
    space: SpaceConfig = SpaceConfig()  # the interaction space timed (the default one)
    paper: bool = True  # also time the paper's configuration (space.PAPER_SPACE) on the same inputs
    bank: int = 8  # first-clip windows of the environment
    data: str = source_field()  # source data for the sigma^2 of r_smooth
    cache: str = cache_field()  # dataset cache directory
    sigma_windows: int = 32  # real windows sigma^2 is measured on
    seed: int = 0  # PRNG seed (same seed, same result)
    devices: int = 1  # devices the environments and a scene's units are split over (0: all available)
    planners: tuple[str, ...] = ("random", "learned")  # rollouts timed per planner (empty: none)
    rollout_clips: int = 4  # clips of each timed rollout


def choose_model(config: BenchConfig):
    """(description, TwoCharacterModel) by the precedence in the module docstring."""
    from benchmarks.sampler import random_model
    from mcia.cli import portable
    from mcia.diffusion import pretrained
    from mcia.diffusion.denoiser import DenoiserConfig

    if config.model:
        return f"model {config.model}", pretrained.load_model(config.model)
    if pretrained.DEFAULT_MODEL_PATH.is_file():
        return f"built-in model {portable(str(pretrained.DEFAULT_MODEL_PATH))}", pretrained.load_default()
    if config.fallback_model and Path(config.fallback_model).is_file():
        return f"checkpoint {config.fallback_model}", pretrained.load_model(config.fallback_model)
    return "CPU default config, random parameters", random_model(DenoiserConfig.cpu_default(num_motion_types=1))


def seam_sigma2(config: BenchConfig, seam: int) -> tuple[float, str]:
    """sigma^2 of r_smooth from real windows, or the fallback constant. -> (value, source)."""
    from mcia.data.dataset import DatasetConfig, prepare
    from mcia.interaction.env import data_seam_sigma2

    try:
        data, _, _ = prepare(DatasetConfig(bvh_dir=config.data, cache=config.cache))
    except (OSError, ValueError) as e:
        return SIGMA2_FALLBACK, f"constant (no data: {str(e).splitlines()[0][:80]})"
    windows = data.test if len(data.test) else data.train
    pick = np.linspace(0, len(windows) - 1, min(config.sigma_windows, len(windows))).astype(int)
    return data_seam_sigma2(windows[pick], seam), f"data ({len(pick)} windows)"


def timed_calls(fn, repeats: int) -> tuple[float, int]:
    """Warm up once, then mean seconds of ``repeats`` calls (of the warm-up call alone when it is
    slower than ``LONG_S``). ``fn`` blocks until its result is ready. -> (seconds, calls timed)."""
    t = time.perf_counter()
    fn()
    first = time.perf_counter() - t
    if first > LONG_S or repeats < 1:
        return first, 1
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.mean(times)), repeats


def env_point(env, params, batch: int, config: BenchConfig, mesh=None) -> dict:
    """Compile and time ``jit(vmap(env.step))`` over ``batch`` environments (split over ``mesh``)."""
    import jax
    import jax.numpy as jnp

    from mcia import sharding
    from mcia.interaction import groups as G

    key = jax.random.PRNGKey(config.seed)
    k_reset, k_run = jax.random.split(key)
    _, states = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(jax.random.split(k_reset, batch), params)
    if mesh is not None:
        states = sharding.shard_batch(states, mesh)
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    actions = jnp.zeros((batch,), jnp.int32)
    keys = jax.random.split(k_run, batch)
    t = time.perf_counter()
    compiled = step.lower(keys, states, actions, params).compile()
    compile_s = time.perf_counter() - t
    carry = {"state": states, "key": k_run}

    def one_step():
        k_act, k_step, carry["key"] = jax.random.split(carry["key"], 3)
        acts = jax.random.randint(k_act, (batch,), 0, G.NUM_ACTIONS)
        out = compiled(jax.random.split(k_step, batch), carry["state"], acts, params)
        jax.block_until_ready(out)
        carry["state"] = out[1]

    seconds, timed = timed_calls(one_step, config.timed_steps)
    return {"envs": batch, "compile_s": round(compile_s, 2), "step_s": round(seconds, 3), "steps_timed": timed,
            "env_steps_per_s": round(batch / seconds, 3)}


def placed_scene(characters: int, bank, space, seed: int):
    """A scene whose every pair stands on the start grid with a bank window as its last clip."""
    import jax
    import jax.numpy as jnp

    from mcia.interaction import scene as SC

    scene, _ = SC.empty_scene(characters, space)
    capacity = scene.real.shape[0]
    yaw, origin = SC.placement_frames(characters, capacity, key=jax.random.PRNGKey(seed))
    pick = jnp.arange(capacity // 2) % bank.shape[0]
    windows = jax.vmap(SC.place_window)(bank[pick], jnp.asarray(yaw), jnp.asarray(origin))
    window = windows.reshape((capacity,) + windows.shape[2:])
    return scene._replace(window=window, observed=scene.real)


def scene_point(net, bank, characters: int, space, config: BenchConfig, mesh=None) -> dict:
    """Compile and time one ``jit(scene_clip)`` for a scene of ``characters`` (units over ``mesh``)."""
    import jax

    from mcia.interaction import scene as SC

    scene = placed_scene(characters, bank, space, config.seed)
    key = jax.random.PRNGKey(config.seed + characters)
    actions = SC.random_policy(key, scene)
    clip = jax.jit(lambda n, k, s, a: SC.scene_clip(n, k, s, a, space, mesh=mesh))
    t = time.perf_counter()
    compiled = clip.lower(net, key, scene, actions).compile()
    compile_s = time.perf_counter() - t
    seconds, timed = timed_calls(lambda: jax.block_until_ready(compiled(net, key, scene, actions)),
                                 config.scene_repeats)
    return {"characters": characters, "units": int(scene.units.shape[0]), "compile_s": round(compile_s, 2),
            "clip_s": round(seconds, 3), "clips_timed": timed}


def rollout_point(net, bank, characters: int, space, policy, config: BenchConfig, mesh=None) -> dict:
    """Compile and time one ``jit(scene.rollout)`` of ``config.rollout_clips`` clips under ``policy``
    from the placed scene of :func:`scene_point`. -> per-clip seconds and the groups generated."""
    import jax

    from mcia.interaction import groups as G
    from mcia.interaction import scene as SC

    scene = placed_scene(characters, bank, space, config.seed)
    key = jax.random.PRNGKey(config.seed + 2 * characters)
    roll = jax.jit(lambda n, k, s: SC.rollout(n, k, s, config.rollout_clips, policy, space, mesh=mesh))
    t = time.perf_counter()
    compiled = roll.lower(net, key, scene).compile()
    compile_s = time.perf_counter() - t
    out = {}

    def run():
        out["clips"] = jax.block_until_ready(compiled(net, key, scene))[1]

    seconds, timed = timed_calls(run, config.scene_repeats)
    # The groups the packed layout generates per clip: every slot the units' re-groupings fill.
    actions = np.asarray(out["clips"].actions)  # [T, U]
    groups = float(np.mean(np.sum(np.asarray(G.SLOT_VALID)[actions], axis=(1, 2))))
    return {"compile_s": round(compile_s, 2), "clip_s": round(seconds / config.rollout_clips, 3),
            "rollouts_timed": timed, "groups_per_clip": round(groups, 1)}


def main(argv: list[str] | None = None) -> dict:
    from mcia.cli import parse_config

    config = parse_config(BenchConfig, argv, description=__doc__)
    if not config.envs or min(config.envs) < 1 or not config.characters or min(config.characters) < 2:
        raise ValueError(f"--envs must be >= 1 and --characters >= 2, got {config.envs} and {config.characters}")
    if config.planners and config.rollout_clips < 1:
        raise ValueError(f"--rollout-clips must be >= 1, got {config.rollout_clips}")

    import jax
    import jax.numpy as jnp

    from mcia import sharding
    from mcia.interaction import env as E
    from mcia.interaction import scene as SC
    from mcia.planner import policy_by_name

    mesh = sharding.make_mesh(config.devices or None)  # first: it may start jax.distributed
    policies = {name: policy_by_name(name, flag="--planners") for name in config.planners}  # bad names fail first
    for batch in config.envs:
        sharding.check_divisible(batch, mesh, "--envs")
    mesh = mesh if sharding.mesh_size(mesh) > 1 else None
    name, model = choose_model(config)
    print(f"model: {name} (width {model.config.width}, {model.config.blocks} blocks); "
          f"device: {jax.devices()[0].platform} x{sharding.mesh_size(mesh)}", flush=True)
    net = model.net()
    space = for_model(model, config.space, name)
    if space.window > model.config.max_frames:
        raise ValueError(f"window {space.window} frames is longer than the model's max_frames "
                         f"{model.config.max_frames}")

    t = time.perf_counter()
    bank = jax.block_until_ready(E.generate_bank(net, jax.random.PRNGKey(config.seed), config.bank, space))
    bank_s = time.perf_counter() - t
    sigma2, sigma_source = seam_sigma2(config, space.observed)
    print(f"bank: {config.bank} windows in {bank_s:.1f} s (compile included); r_smooth sigma^2 {sigma2:.4g} "
          f"from {sigma_source}", flush=True)
    params = E.EnvParams(net=net, bank=bank, smooth_sigma2=jnp.float32(sigma2))
    spaces = {"": space, **({"paper_": PAPER_SPACE} if config.paper else {})}
    result: dict = {}
    for prefix, sp in spaces.items():
        name_of = "paper configuration" if prefix else "default"
        print(f"{name_of}: {sp.order} order, {sp.layout} layout, {sp.steps_label}", flush=True)
        env = E.InteractionEnv(E.EnvConfig(space=sp, pair_distance=SC.PAIR_SPACING))
        for batch in config.envs:
            point = env_point(env, params, batch, config, mesh)
            print(f"  env x{batch}: compile {point['compile_s']} s, {point['step_s']} s a step "
                  f"({point['steps_timed']} timed), {point['env_steps_per_s']} env steps/s", flush=True)
            result[f"{prefix}env_steps_per_s_{batch}"] = point["env_steps_per_s"]
            result[f"{prefix}env_compile_s_{batch}"] = point["compile_s"]
        for n in config.characters:
            point = scene_point(net, bank, n, sp, config, mesh)
            factor = round(sp.new / FPS / point["clip_s"], 3)
            print(f"  scene N={n} ({point['units']} units): compile {point['compile_s']} s, one clip {point['clip_s']} s "
                  f"({point['clips_timed']} timed): {factor}x real time", flush=True)
            result[f"{prefix}scene_clip_s_{n}"] = point["clip_s"]
            result[f"{prefix}scene_compile_s_{n}"] = point["compile_s"]
            result[f"{prefix}realtime_factor_{n}"] = factor
            for planner, policy in policies.items():
                label = Path(planner).stem if planner.endswith(".msgpack") else planner
                point = rollout_point(net, bank, n, sp, policy, config, mesh)
                factor = round(sp.new / FPS / point["clip_s"], 3)
                print(f"  rollout N={n}, {planner} planner: compile {point['compile_s']} s, {point['clip_s']} s a clip "
                      f"({config.rollout_clips} clips, {point['groups_per_clip']} groups each): {factor}x real time",
                      flush=True)
                result[f"{prefix}rollout_clip_s_{label}_{n}"] = point["clip_s"]
                result[f"{prefix}groups_per_clip_{label}_{n}"] = point["groups_per_clip"]
                result[f"{prefix}realtime_factor_{label}_{n}"] = factor
    if config.paper:
        for batch in config.envs:
            result[f"speedup_env_{batch}"] = round(result[f"env_steps_per_s_{batch}"]
                                                   / result[f"paper_env_steps_per_s_{batch}"], 2)
        for n in config.characters:
            result[f"speedup_scene_{n}"] = round(result[f"paper_scene_clip_s_{n}"] / result[f"scene_clip_s_{n}"], 2)
    if 16 in config.characters and 64 in config.characters:
        result["scene_clip_ratio_64_16"] = round(result["scene_clip_s_64"] / result["scene_clip_s_16"], 2)
    result.update({
        "model": name,
        "ddim_steps": space.sampler.num_steps,
        "solver": space.sampler.solver,
        "order": space.order,
        "layout": space.layout,
        **({"paper_ddim_steps": PAPER_SPACE.sampler.num_steps, "paper_solver": PAPER_SPACE.sampler.solver,
            "paper_order": PAPER_SPACE.order,
            "paper_layout": PAPER_SPACE.layout} if config.paper else {}),
        "window": space.window,
        "observed": space.observed,
        "bank": config.bank,
        "bank_s": round(bank_s, 2),
        "smooth_sigma2": round(float(sigma2), 4),
        "device": jax.devices()[0].platform,
        "devices": sharding.mesh_size(mesh),
    })
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    from mcia.cli import run_main

    run_main(main)
