"""Throughput against the device count: environments and scene units split over a mesh.

    python -m benchmarks.scaling [--devices 1 2 4] [--tiny] [--envs 8] [--characters 16] [--ddim-steps 2]

For each device count ``n`` a fresh subprocess (``--worker n``) runs with
``XLA_FLAGS=--xla_force_host_platform_device_count=n`` (on a GPU/TPU machine the flag only
touches the unused host platform and the mesh takes the first ``n`` accelerators) and measures,
on a mesh of ``n`` devices (``mcia.sharding.make_mesh``):

- env steps/s: ``jit(vmap(env.step))`` over ``--envs`` environments whose keys, states and
  actions are split over the mesh (``shard_batch``), parameters replicated;
- scene clips/s: ``jit(scene_clip)`` of a scene of ``--characters`` (bank windows placed on the
  start grid, as in ``benchmarks.env``) with its planning units split over the mesh.

Each program is compiled ahead of time (``compile_s``, reported apart), called once to warm up,
then timed over ``--timed-steps`` steps / ``--scene-repeats`` clips. The model: the built-in one
(``pretrained.load_default()``), or with ``--tiny`` a width-32 random one (a smoke test).

Forced host devices on a CPU share the same cores: on a 2-core machine no speed-up is expected,
the figures show what splitting costs; the speed-up is for machines with several accelerators.

Prints a table and, last, one JSON line: ``devices``, ``env_steps_per_s``, ``scene_clips_per_s``,
``compile_s`` (lists in the order of ``devices``), the platform, the model and the settings.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass

from mcia.diffusion.sampler import SamplerConfig
from mcia.interaction.space import SpaceConfig

FORCE_FLAG = "--xla_force_host_platform_device_count"


@dataclass(frozen=True)
class ScalingConfig:
    """Mirrored one to one on the command line."""

    devices: tuple[int, ...] = (1, 2, 4)  # device counts to compare, each in a fresh process
    tiny: bool = False  # a width-32 random model instead of the built-in one
    envs: int = 8  # a multiple of every device count
    characters: int = 16  # 4 planning units
    timed_steps: int = 2  # timed environment steps (after one warm-up step)
    scene_repeats: int = 2  # timed scene clips (after one warm-up clip)
    # The interaction space at 2 DDIM steps: the scaling, not the sampler, is measured
    space: SpaceConfig = SpaceConfig(sampler=SamplerConfig(num_steps=2))
    bank: int = 4  # first-clip windows of the environment
    seed: int = 0  # PRNG seed (same seed, same result)
    worker: int = 0  # internal: measure here on this many devices and print one JSON line


def _model(config: ScalingConfig):
    """(description, net, SpaceConfig)."""
    from mcia.diffusion import pretrained

    if config.tiny:
        from benchmarks.sampler import random_model
        from mcia.diffusion.denoiser import DenoiserConfig

        model = random_model(DenoiserConfig(width=32, blocks=1, heads=2, ffn=64, max_frames=16, num_motion_types=1,
                                            dropout=0.0))
        return "tiny random (width 32, 1 block)", model.net(), dataclasses.replace(config.space, observed=4, new=6)
    model = pretrained.load_default()
    return f"built-in (width {model.config.width}, {model.config.blocks} blocks)", model.net(), config.space


def _timed(fn, repeats: int) -> float:
    """Mean seconds of ``repeats`` calls after one warm-up call; ``fn`` blocks on its result."""
    fn()
    t = time.perf_counter()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - t) / repeats


def measure(config: ScalingConfig, devices: int) -> dict:
    """Env steps/s and scene clips/s on a mesh of ``devices`` devices, in this process."""
    import jax
    import jax.numpy as jnp

    from benchmarks.env import placed_scene
    from mcia import sharding
    from mcia.interaction import env as E
    from mcia.interaction import groups as G
    from mcia.interaction import scene as SC

    mesh = sharding.make_mesh(devices)
    sharding.check_divisible(config.envs, mesh, "--envs")
    name, net, space = _model(config)
    bank = E.generate_bank(net, jax.random.PRNGKey(config.seed), config.bank, space)
    params = E.EnvParams(net=net, bank=bank, smooth_sigma2=jnp.float32(1.0))
    env = E.InteractionEnv(E.EnvConfig(space=space, pair_distance=SC.PAIR_SPACING))
    params = sharding.replicate(params, mesh)

    k_reset, k_run = jax.random.split(jax.random.PRNGKey(config.seed))
    _, states = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(jax.random.split(k_reset, config.envs), params)
    step = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None)))
    carry = {"states": sharding.shard_batch(states, mesh), "key": k_run}

    def inputs():
        k_act, k_step, carry["key"] = jax.random.split(carry["key"], 3)
        actions = jax.random.randint(k_act, (config.envs,), 0, G.NUM_ACTIONS)
        return sharding.shard_batch((jax.random.split(k_step, config.envs), actions), mesh)

    keys, actions = inputs()
    t = time.perf_counter()
    compiled_step = step.lower(keys, carry["states"], actions, params).compile()
    env_compile = time.perf_counter() - t

    def one_step():
        keys, actions = inputs()
        out = jax.block_until_ready(compiled_step(keys, carry["states"], actions, params))
        carry["states"] = out[1]

    step_s = _timed(one_step, config.timed_steps)

    scene = placed_scene(config.characters, bank, space, config.seed)
    key = jax.random.PRNGKey(config.seed + 1)
    scene_actions = SC.random_policy(key, scene)
    clip = jax.jit(lambda n, k, s, a: SC.scene_clip(n, k, s, a, space, mesh=mesh))
    t = time.perf_counter()
    compiled_clip = clip.lower(params.net, key, scene, scene_actions).compile()
    scene_compile = time.perf_counter() - t
    clip_s = _timed(lambda: jax.block_until_ready(compiled_clip(params.net, key, scene, scene_actions)),
                    config.scene_repeats)
    units = int(scene.units.shape[0])
    return {
        "devices": devices, "platform": jax.devices()[0].platform, "model": name, "units": units,
        "units_split": units % devices == 0,
        "env_steps_per_s": round(config.envs / step_s, 3), "scene_clips_per_s": round(1.0 / clip_s, 3),
        "env_compile_s": round(env_compile, 2), "scene_compile_s": round(scene_compile, 2),
        "compile_s": round(env_compile + scene_compile, 2),
    }


def _worker_argv(config: ScalingConfig, devices: int) -> list[str]:
    from mcia.cli import command_flags

    worker = dataclasses.replace(config, devices=ScalingConfig.devices, worker=devices)
    return [sys.executable, "-m", "benchmarks.scaling"] + [a for flag in command_flags(worker) for a in flag.split()]


def run_worker(config: ScalingConfig, devices: int) -> dict:
    """``measure`` in a fresh process with ``devices`` forced host devices."""
    env = dict(os.environ)
    flags = " ".join(f for f in env.get("XLA_FLAGS", "").split() if not f.startswith(FORCE_FLAG))
    env["XLA_FLAGS"] = f"{flags} {FORCE_FLAG}={devices}".strip()
    proc = subprocess.run(_worker_argv(config, devices), env=env, capture_output=True, text=True)
    if proc.returncode:
        last = (proc.stderr.strip().splitlines() or ["no output"])[-1]
        raise ValueError(f"benchmark worker with {devices} devices failed ({proc.returncode}): {last}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main(argv: list[str] | None = None) -> dict:
    from mcia.cli import parse_config

    config = parse_config(ScalingConfig, argv, description=__doc__)
    if config.worker:
        point = measure(config, config.worker)
        print(json.dumps(point))
        return point
    if not config.devices or min(config.devices) < 1:
        raise ValueError(f"--devices must be positive device counts, got {config.devices}")
    bad = [n for n in config.devices if config.envs % n]
    if bad:
        raise ValueError(f"--envs {config.envs} is not divisible by the device count(s) {bad}")
    print(f"{config.envs} environments, a scene of {config.characters} characters, {config.space.sampler.num_steps} DDIM steps, "
          f"{config.space.order} order; each device count in a fresh process", flush=True)
    print(f"{'devices':>7} {'env steps/s':>12} {'scene clips/s':>14} {'compile s':>10}", flush=True)
    points = []
    for n in config.devices:
        point = run_worker(config, n)
        points.append(point)
        note = "" if point["units_split"] else f" (units {point['units']} not a multiple of {n}: replicated)"
        print(f"{n:>7} {point['env_steps_per_s']:>12.3f} {point['scene_clips_per_s']:>14.3f} "
              f"{point['compile_s']:>10.1f}{note}", flush=True)
    platform = points[0]["platform"]
    cores = os.cpu_count()
    note = (f"forced host devices on a {cores}-core CPU share the same cores: no speed-up is expected here"
            if platform == "cpu" else f"{platform} devices")
    print(f"note: {note}", flush=True)
    result = {
        "devices": list(config.devices),
        "env_steps_per_s": [p["env_steps_per_s"] for p in points],
        "scene_clips_per_s": [p["scene_clips_per_s"] for p in points],
        "compile_s": [p["compile_s"] for p in points],
        "env_compile_s": [p["env_compile_s"] for p in points],
        "scene_compile_s": [p["scene_compile_s"] for p in points],
        "platform": platform,
        "cpu_cores": cores,
        "model": points[0]["model"],
        "envs": config.envs,
        "characters": config.characters,
        "units": points[0]["units"],
        "ddim_steps": config.space.sampler.num_steps,
        "order": config.space.order,
        "note": note,
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    from mcia.cli import run_main

    run_main(main)
