"""Batch axes over devices: sharded results equal single-device results.

The device checks run in one subprocess with four forced host devices
(``XLA_FLAGS=--xla_force_host_platform_device_count=4``, ``JAX_PLATFORMS=cpu``) so that this test
process keeps its single device; the subprocess is this file run as a script and prints one JSON
line of measurements that the tests below read. Each pair of programs (mesh None vs a 4-device
mesh) is compiled ahead of time and the sharded one must contain collectives: proof that it was
partitioned, not just run on one device.

Everything model-driven runs a tiny denoiser (width 32, one block) with random parameters on
windows of H = 4 observed + w = 6 new frames and 2 DDIM steps, under XLA's cheaper optimisation
level (both programs of a pair alike).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mcia import sharding

FORCED = 4
HERE = Path(__file__).resolve()
RTOL, ATOL = 1e-4, 1e-6  # float32 reductions in another order (minibatch means, advantage normalisation)
COLLECTIVES = ("all-gather", "all-reduce", "all-to-all", "collective-permute", "reduce-scatter")


# =========================================================================== in this process


def test_make_mesh_takes_all_devices_by_default_and_refuses_more():
    mesh = sharding.make_mesh()
    assert mesh.axis_names == ("batch",) and mesh.devices.size == len(jax.devices())
    assert sharding.make_mesh(1).devices.size == 1
    with pytest.raises(ValueError, match=rf"{len(jax.devices()) + 1} devices asked for, only {len(jax.devices())}"):
        sharding.make_mesh(len(jax.devices()) + 1)
    with pytest.raises(ValueError, match="at least 1"):
        sharding.make_mesh(0)


def test_one_device_mesh_changes_nothing():
    tree = {"x": jnp.arange(6.0), "y": jnp.zeros((3, 2))}
    assert sharding.constrain_batch(tree, None) is tree
    assert sharding.constrain_batch(tree, sharding.make_mesh(1)) is tree
    assert sharding.constrain_replicated(tree, None) is tree
    placed = sharding.shard_batch(tree, sharding.make_mesh(1))  # any size divides one device
    np.testing.assert_array_equal(placed["x"], tree["x"])
    sharding.check_divisible(7, None)


def test_shard_batch_names_a_leaf_without_the_axis():
    with pytest.raises(ValueError, match=r"shape \(\) has no axis 0"):
        sharding.shard_batch(jnp.float32(1.0), sharding.make_mesh(1))


def test_distributed_settings_from_the_environment():
    assert sharding.distributed_settings({}) is None
    assert sharding.maybe_initialize_distributed({}) is None  # a single process: nothing started
    full = {"JAX_COORDINATOR_ADDRESS": "10.0.0.1:1234", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "1"}
    assert sharding.distributed_settings(full) == {"method": "explicit", "coordinator_address": "10.0.0.1:1234",
                                                   "num_processes": 2, "process_id": 1}
    short = {"COORDINATOR_ADDRESS": "h:1", "NUM_PROCESSES": "4", "PROCESS_ID": "0"}
    assert sharding.distributed_settings(short)["num_processes"] == 4
    # Half set: an error naming what is missing, never a silent single-process run.
    with pytest.raises(ValueError, match="JAX_NUM_PROCESSES, JAX_PROCESS_ID missing"):
        sharding.distributed_settings({"JAX_COORDINATOR_ADDRESS": "h:1"})
    with pytest.raises(ValueError, match="JAX_COORDINATOR_ADDRESS missing"):
        sharding.distributed_settings({"JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "0"})
    with pytest.raises(ValueError, match="process id 2 is not in 0..1"):
        sharding.distributed_settings(dict(full, JAX_PROCESS_ID="2"))
    with pytest.raises(ValueError, match=r"JAX_NUM_PROCESSES='two' is not an integer"):
        sharding.distributed_settings(dict(full, JAX_NUM_PROCESSES="two"))
    slurm = {"SLURM_JOB_ID": "7", "SLURM_STEP_NODELIST": "n[1-2]", "SLURM_NTASKS": "2", "SLURM_PROCID": "0",
             "SLURM_LOCALID": "0"}
    assert sharding.distributed_settings(slurm) == {"method": "slurm"}
    assert sharding.distributed_settings(dict(slurm, SLURM_NTASKS="1")) is None  # one task: single process
    assert sharding.distributed_settings(dict(slurm, MCIA_DISTRIBUTED="0")) is None
    with pytest.raises(ValueError, match="SLURM_PROCID"):
        sharding.distributed_settings({k: v for k, v in slurm.items() if k != "SLURM_PROCID"})
    assert sharding.distributed_settings({"MCIA_DISTRIBUTED": "1"}) == {"method": "requested"}
    with pytest.raises(ValueError, match="MCIA_DISTRIBUTED='yes'"):
        sharding.distributed_settings({"MCIA_DISTRIBUTED": "yes"})
    ompi = {"OMPI_MCA_orte_hnp_uri": "1.2.3.4:5", "OMPI_COMM_WORLD_SIZE": "2", "OMPI_COMM_WORLD_RANK": "1"}
    assert sharding.distributed_settings(ompi) == {"method": "ompi"}


def test_devices_flag_may_change_on_resume():
    from experiments import ppo as main_ppo

    fields = {f.name for f in main_ppo.dataclasses.fields(main_ppo.MainConfig)}
    assert "devices" in fields and ("devices",) in main_ppo.RESUMABLE_FIELDS
    assert main_ppo.MainConfig().devices == 0


def test_scaling_benchmark_worker_gets_the_same_settings():
    import dataclasses

    from benchmarks import scaling
    from mcia.cli import parse_config

    space = scaling.SpaceConfig(order="parallel", first_clip_steps=0, sampler=scaling.SamplerConfig(num_steps=1))
    config = scaling.ScalingConfig(devices=(1, 2), tiny=True, envs=4, space=space)
    argv = scaling._worker_argv(config, 2)
    assert argv[1:3] == ["-m", "benchmarks.scaling"]
    worker = parse_config(scaling.ScalingConfig, argv[3:])
    assert worker == dataclasses.replace(config, worker=2, devices=scaling.ScalingConfig().devices)
    with pytest.raises(ValueError, match=r"--envs 6 is not divisible by the device count\(s\) \[4\]"):
        scaling.main(["--envs", "6", "--devices", "1", "2", "4"])


# =========================================================================== forced host devices


@pytest.fixture(scope="module")
def forced():
    """The subprocess's measurements (see ``_forced_checks``)."""
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={FORCED}", JAX_PLATFORMS="cpu")
    env["PYTHONPATH"] = os.pathsep.join([str(HERE.parents[1]), str(HERE.parent), env.get("PYTHONPATH", "")])
    # 182 s in a full suite on an AVX2 EPYC: the timeout only bounds a hang.
    proc = subprocess.run([sys.executable, str(HERE)], env=env, capture_output=True, text=True, timeout=900)
    if proc.returncode:
        pytest.fail(f"forced-device subprocess failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def test_forced_devices_are_there(forced):
    assert forced["devices"] == FORCED and forced["mesh2"] == 2


def test_ppo_chunk_sharded_equals_single_device(forced):
    p = forced["ppo"]
    assert p["sharded_collectives"] and not p["single_collectives"]
    assert p["env_state_spec"] == "batch" and p["env_state_devices"] == FORCED
    assert p["params_spec"] == "replicated"
    assert p["max_rel_diff"] <= 1.0, p  # within RTOL of each leaf's scale, or ATOL
    assert p["trained"], "the chunk did not train: the comparison would be vacuous"
    assert p["resume_diff"] == 0.0


def test_ppo_refuses_indivisible_env_count(forced):
    assert "num_envs 6 is not divisible by the device count 4" in forced["ppo"]["indivisible_error"]
    assert "--envs 6 is not divisible by the device count 4" in forced["main_errors"]["indivisible"]
    assert "8 devices asked for, only 4 available" in forced["main_errors"]["too_many"]


def test_scene_rollout_sharded_equals_single_device(forced):
    s = forced["scene"]
    assert s["units"] == 4 and s["sharded_collectives"] and not s["single_collectives"]
    assert s["max_abs_diff"] < 1e-4 * max(1.0, s["scale"]), s
    assert s["moved"], "the rollout produced no motion: the comparison would be vacuous"


def test_scene_with_indivisible_units_runs_replicated(forced):
    s = forced["scene_3_units"]
    assert s["units"] == 3 and s["max_abs_diff"] < 1e-4 * max(1.0, s["scale"]), s


def test_seed_batch_via_shard_batch(forced):
    g = forced["seeds"]
    assert g["out_spec"] == "batch" and g["out_devices"] == FORCED and g["shard_shapes"] == [[2, 5]] * FORCED
    assert g["max_abs_diff"] < 1e-5, g
    assert g["axis1_spec"] == [None, "batch"]
    assert "size 6, not divisible by the device count 4" in g["indivisible_error"]


def test_evaluation_sharded_equals_single_device(forced):
    e = forced["evaluation"]
    # Split over the devices; seeds are independent, so the program needs no collective at all.
    assert e["out_devices"] == FORCED, e
    assert e["max_rel_diff"] < 1.0, e


# --------------------------------------------------------------------------- the subprocess


def _spec(array) -> str:
    spec = tuple(array.sharding.spec)
    return "replicated" if not any(spec) else ",".join(str(s) for s in spec if s)


def _max_diff(a, b, relative: bool) -> float:
    """Largest ``|a - b|`` over the leaves of two trees; relative: as a fraction of what
    ``allclose`` allows a leaf, ``ATOL + RTOL * (its largest |a|)`` (a leaf's own scale:
    optimiser moments are ~1e-10, returns ~1; a loss near 0 is a difference of large terms)."""
    worst = 0.0
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
        if x.size:
            d = float(np.abs(x - y).max())
            if relative:
                d /= ATOL + RTOL * float(np.abs(x).max())
            worst = max(worst, d)
    return worst


def _has_collectives(compiled) -> bool:
    text = compiled.as_text()
    return any(c in text for c in COLLECTIVES)


def _error(fn) -> str:
    try:
        fn()
    except ValueError as e:
        return str(e)
    return ""


def _forced_checks() -> dict:
    from denoiser_helpers import random_denoiser_params
    from mcia import representation as rep
    from mcia.diffusion.denoiser import DenoiserConfig, InteractionDenoiser
    from mcia.diffusion.net import make_net
    from mcia.diffusion.sampler import SamplerConfig
    from mcia.interaction import env as E
    from mcia.interaction import scene as SC
    from mcia.interaction import space as S
    from mcia.planner import ppo

    h, new = 4, 6
    cfg = S.SpaceConfig(observed=h, new=new, first_clip_steps=0, sampler=SamplerConfig(num_steps=2))
    tiny = DenoiserConfig(width=32, blocks=1, heads=2, ffn=64, max_frames=16, num_motion_types=1, dropout=0.0)
    stats = rep.NormStats(np.zeros(rep.FEATURE_DIM, np.float32), np.ones(rep.FEATURE_DIM, np.float32))
    module = InteractionDenoiser(tiny)

    def apply(params, x, t, c):
        return module.apply(params, x, t, c, deterministic=True)

    net = make_net(apply, random_denoiser_params(tiny, h + new), stats, 0, tiny.null_motion_type)
    mesh = sharding.make_mesh()
    out: dict = {"devices": int(mesh.devices.size), "mesh2": int(sharding.make_mesh(2).devices.size)}

    # (a) PPO: init and a chunk of two updates over 4 environments.
    # All ten actions: under "partnered" a full unit's allowed actions all hold two pair blocks, so the
    # pair score's bias shifts every allowed logit alike, its gradient is rounding noise, and Adam
    # turns that noise into steps that differ with the reduction order (a parameter with no effect).
    env = E.InteractionEnv(E.EnvConfig(space=cfg, episode_clips=2, novelty_window=3, pair_distance=2.0,
                                       actions="all"))
    bank = E.generate_bank(net, jax.random.PRNGKey(3), 2, cfg)
    params = E.EnvParams(net=net, bank=bank, smooth_sigma2=jnp.float32(1e8))
    config = ppo.PPOConfig(num_envs=4, rollout_steps=2, num_updates=2, update_epochs=1, num_minibatches=2, hidden=16,
                           layers=1)
    results = {}
    for name, m in (("single", None), ("sharded", mesh)):
        trainer = ppo.make_train(config, env, params, mesh=m)
        runner = jax.jit(trainer.init)(jax.random.PRNGKey(0))
        chunk = jax.jit(trainer.train_chunk, static_argnums=1).lower(runner, 2).compile()
        results[name] = (runner, chunk(runner), _has_collectives(chunk), chunk)
    (r0, (r1, m1), c1, _), (s0, (s1, ms), cs, sharded_chunk) = results["single"], results["sharded"]
    # Resume: the sharded runner through a checkpoint file, placed back on the mesh, fits the
    # compiled chunk as it is (an ahead-of-time executable refuses other layouts).
    from mcia import checkpoint

    with tempfile.TemporaryDirectory() as tmp:
        path = checkpoint.save(Path(tmp) / "runner.msgpack", s1, {})
        loaded, _ = checkpoint.load(path, s1)
    resumed = sharded_chunk(ppo.place_runner(loaded, mesh))
    again = sharded_chunk(s1)
    out["ppo"] = {
        "max_rel_diff": _max_diff((r0, r1.train_state.params, r1.env_state, r1.obs, m1),
                                  (s0, s1.train_state.params, s1.env_state, s1.obs, ms), relative=True),
        "single_collectives": c1, "sharded_collectives": cs,
        "env_state_spec": _spec(s1.env_state.window), "env_state_devices": len(s1.env_state.window.devices()),
        "params_spec": _spec(jax.tree_util.tree_leaves(s1.train_state.params)[0]),
        "resume_diff": _max_diff(again, resumed, relative=False),
        "trained": bool(_max_diff(r0.train_state.params, r1.train_state.params, relative=False) > 0),
        "indivisible_error": _error(lambda: ppo.make_train(ppo.PPOConfig(num_envs=6, num_minibatches=1), env,
                                                           params, mesh=mesh)),
    }
    from experiments import ppo as main_ppo

    out["main_errors"] = {
        "indivisible": _error(lambda: main_ppo.main(["--envs", "6", "--num-minibatches", "1", "--devices", "4",
                                                     "--out", os.devnull])),
        "too_many": _error(lambda: main_ppo.main(["--devices", "8", "--out", os.devnull])),
    }

    # (b) a scene of 16 characters (4 units): two clips of a random-policy rollout.
    start = jax.jit(SC.start_scene, static_argnums=(2, 3))
    scene, _ = start(net, jax.random.PRNGKey(0), 16, cfg)
    key = jax.random.PRNGKey(1)
    runs = {}
    for name, m in (("single", None), ("sharded", mesh)):
        fn = jax.jit(lambda n, k, s, m=m: SC.rollout(n, k, s, 2, SC.random_policy, cfg, mesh=m))
        compiled = fn.lower(net, key, scene).compile()
        runs[name] = (compiled(net, key, scene), _has_collectives(compiled))
    (a, ca), (b, cb) = runs["single"], runs["sharded"]
    out["scene"] = {"units": int(scene.units.shape[0]), "max_abs_diff": _max_diff(a, b, relative=False),
                    "scale": float(np.abs(np.asarray(a[1].positions)).max()),
                    "single_collectives": ca, "sharded_collectives": cb,
                    "moved": bool(np.abs(np.asarray(a[0].window) - np.asarray(scene.window)).max() > 1e-3)}
    # 12 characters: 3 units on 4 devices, constrained replicated.
    scene3, _ = start(net, jax.random.PRNGKey(2), 12, cfg)
    actions = jnp.asarray([1, 0, 2], jnp.int32)
    clips = [jax.jit(lambda n, k, s, a, m=m: SC.scene_clip(n, k, s, a, cfg, mesh=m))(net, key, scene3, actions)
             for m in (None, mesh)]
    out["scene_3_units"] = {"units": int(scene3.units.shape[0]), "max_abs_diff": _max_diff(*clips, relative=False),
                            "scale": float(np.abs(np.asarray(clips[0][1])).max())}

    # (c) a function vmapped over seeds (what an evaluation is): keys split over the devices.
    weights = jax.random.normal(jax.random.PRNGKey(5), (3, 5))

    def per_seed(k, w):
        walk = jnp.cumsum(jax.random.normal(k, (4, 3)), axis=0)
        return jnp.tanh(walk @ w)  # [4, 5]

    run = jax.jit(jax.vmap(lambda k, w: per_seed(k, w).mean(axis=0), in_axes=(0, None)))
    keys = jax.random.split(jax.random.PRNGKey(6), 8)
    plain = run(keys, weights)
    sharded = run(sharding.shard_batch(keys, mesh), sharding.replicate(weights, mesh))
    out["seeds"] = {
        "max_abs_diff": _max_diff(plain, sharded, relative=False), "out_spec": _spec(sharded),
        "out_devices": len(sharded.devices()), "shard_shapes": [list(s.data.shape) for s in sharded.addressable_shards],
        "axis1_spec": list(sharding.shard_batch(jnp.zeros((3, 8)), mesh, axis=1).sharding.spec),
        "indivisible_error": _error(lambda: sharding.shard_batch({"seeds": jnp.zeros((6, 2))}, mesh)),
    }

    # (d) the batched evaluation (experiments.evaluate): 4 seeds of 8-character episodes.
    from mcia.evaluation import episodes as EV

    eval_cfg = S.SpaceConfig(observed=h, new=new, seam_blend=new, first_clip_steps=0, sampler=SamplerConfig(num_steps=2))
    seeds = jax.random.split(jax.random.PRNGKey(7), 4)
    evals = [EV.make_evaluator(8, 2, SC.random_policy, eval_cfg, half=2, mesh=m) for m in (None, mesh)]
    plain_m, sharded_m = evals[0](net, seeds), evals[1](net, seeds)
    out["evaluation"] = {
        "max_abs_diff": _max_diff(plain_m, sharded_m, relative=False),
        # Each metric at its own scale: the feature moments (sums of squared speeds) are ~1e5.
        "max_rel_diff": _max_diff(plain_m, sharded_m, relative=True),
        "scale": float(np.abs(np.asarray(plain_m.hip_distance)).max()),
        "out_devices": len(sharded_m.hip_distance.devices()),
        "collectives": _has_collectives(evals[1].lower(net, seeds).compile()),
    }
    return out


if __name__ == "__main__":
    print(json.dumps(_forced_checks()))
