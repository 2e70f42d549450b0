"""Several hosts, for real: two processes joined by ``jax.distributed`` on this machine.

Each process has one CPU device (``XLA_FLAGS=--xla_force_host_platform_device_count=1``,
``JAX_PLATFORMS=cpu``) and the README's variables (``JAX_COORDINATOR_ADDRESS=127.0.0.1:<port>``,
``JAX_NUM_PROCESSES=2``, ``JAX_PROCESS_ID``); cross-process collectives go through gloo, JAX's
CPU default. The worker (this file run as a script) runs the PPO main job (``experiments.ppo.main``,
which starts ``jax.distributed`` itself) on a tiny random model, then a scene rollout and the
batched evaluation on a mesh spanning both processes, and saves what it gathered. The reference
is the same worker in one process with two forced host devices: the same mesh shape, so the same
program but for where the collectives run. A third run kills process 1 of a two-process
``python -m experiments.ppo`` once training has started and times how long process 0 takes to stop.

Every child runs under a timeout and is killed when the test ends, whatever happens.
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import os
import re
import resource
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve()
ROOT = HERE.parents[1]
RTOL, ATOL = 1e-5, 1e-6
PEER_TIMEOUT_S = 10  # MCIA_PEER_TIMEOUT of the children: a silent peer is dead after this
# A worker run (import, distributed start, compiles, two updates, scene, evaluation): ~40 CPU s a
# process on a Sapphire Rapids core, ~150 on an AVX2 EPYC core (the three workers took 327 s in a
# full suite there); generous, because the cores are shared (CI, other jobs).
RUN_TIMEOUT_S = 900
# Every child compiles with XLA's backend (LLVM) optimisation off: the workers are mostly compiling,
# and a one-process worker took 97 s (149 CPU s) with the defaults, 63 s (80 CPU s) with this, on the
# EPYC; the file 189 s -> 169 s there. Every run (both sides of each comparison) uses the same flags.
CHILD_XLA_FLAGS = "--xla_backend_optimization_level=0"
TRAINING_BAR = re.compile(r"(^|\r)ppo:\s+\d+%", re.M)  # experiments.ppo's progress bar (tqdm), once training starts
KILL_BOUND_S = 3 * PEER_TIMEOUT_S + 15  # the others must be gone within this after a process is killed
# No reach limit, in the PPO job, the scene and the evaluation alike: the tiny random model's dancers
# wander metres apart, and with the limit no unit would ever re-group.
REACH_M = 0.0
MAIN_FLAGS = ["--envs", "2", "--scene-characters", "4", "--rollout-steps", "2", "--num-minibatches", "1", "--update-epochs", "1",
              "--eval-episodes", "2", "--ddim-steps", "1", "--first-clip-steps", "0", "--bank-size", "2", "--episode-clips", "2",
              "--chunk", "1", "--hidden", "16", "--layers", "1", "--observed", "4", "--new", "6", "--seam-blend", "6",
              "--order", "parallel", "--no-anneal-lr",  # no schedule: --num-updates does not change the program
              "--actions", "all",  # every planner parameter matters (see test_sharding's PPO check)
              "--reach-m", str(REACH_M)]
TIMING_KEYS = {"eval_seconds", "train_seconds", "compile_seconds", "seconds_per_update", "total_seconds"}
# Launcher variables of the machine running the tests must not leak into the children.
FOREIGN_VARS = ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS", "JAX_NUM_PROCESSES", "NUM_PROCESSES",
                "JAX_PROCESS_ID", "PROCESS_ID", "MCIA_DISTRIBUTED", "SLURM_NTASKS", "OMPI_COMM_WORLD_SIZE")


# =========================================================================== helpers


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _env(devices: int, port: int | None = None, process_id: int | None = None, cache: Path | None = None) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in FOREIGN_VARS}
    if cache is not None:  # the killed run reuses the two-process run's programs (process 0 writes the cache)
        env.update(JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    env.update(JAX_PLATFORMS="cpu", XLA_FLAGS=f"--xla_force_host_platform_device_count={devices} {CHILD_XLA_FLAGS}",
               MCIA_PEER_TIMEOUT=str(PEER_TIMEOUT_S), PYTHONUNBUFFERED="1", MPLBACKEND="Agg")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), str(HERE.parent), env.get("PYTHONPATH", "")])
    if port is not None:
        env.update(JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}", JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(process_id))
    return env


@contextlib.contextmanager
def _children():
    """A list to put ``Popen``s in; every one still alive at the end is killed (its process group)."""
    procs: list[subprocess.Popen] = []
    try:
        yield procs
    finally:
        for p in procs:
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=10)


def _spawn(procs: list, argv: list[str], env: dict, log: Path) -> subprocess.Popen:
    with open(log, "w") as f:  # the child keeps its own copy of the descriptor
        p = subprocess.Popen(argv, env=env, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
    procs.append(p)
    return p


def _story(logs: list[Path], chars: int = 2500) -> str:
    """What each log said before the coordination service's shutdown noise began (its first
    ``coordination_service`` line), tail-truncated: the cause, not the barrier's echo of it."""
    parts = []
    for log in logs:
        text = log.read_text() if log.exists() else "(no log)"
        cut = re.search(r"^.*coordination_service.*$", text, flags=re.M)
        head, noise = (text[:cut.start()], len(text) - cut.start()) if cut else (text, 0)
        parts.append(f"--- {log.name} ({noise} characters of coordination-service output after this):\n{head[-chars:]}")
    return "\n".join(parts)


def _wait(procs: list, timeout: float, logs: list[Path]) -> list[int]:
    """Exit codes of ``procs``; pytest.fail with the logs' tails when any is still running after
    ``timeout`` seconds (the context manager then kills it)."""
    deadline = time.monotonic() + timeout
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pytest.fail(f"still running after {timeout} s:\n{_story(logs)}")
    return [p.returncode for p in procs]


def _tiny_model(path: Path) -> Path:
    """A tiny random two-character model file (the same in every process that reads it)."""
    from denoiser_helpers import random_denoiser_params

    from mcia import representation as rep
    from mcia.diffusion import pretrained
    from mcia.diffusion.denoiser import DenoiserConfig

    tiny = DenoiserConfig(width=32, blocks=1, heads=2, ffn=64, max_frames=40, num_motion_types=1, dropout=0.0)
    rng = np.random.default_rng(0)
    stats = rep.NormStats(rng.normal(0.0, 0.1, rep.FEATURE_DIM).astype(np.float32),
                          rng.uniform(0.5, 1.5, rep.FEATURE_DIM).astype(np.float32))
    model = pretrained.make_model(tiny, random_denoiser_params(tiny, 40), stats, ("salsa",))
    return pretrained.save_model_file(path, model)


def _start_worker(procs, tmp: Path, model: Path, name: str, processes: int) -> list[tuple[Path, Path]]:
    """Start the worker in ``processes`` processes (2: one device each, joined by
    jax.distributed; 1: two forced devices). -> (result file, log) of each process."""
    port = _free_port()
    runs = []
    for pid in range(processes):
        env = _env(1, port, pid, tmp / "cache") if processes == 2 else _env(2, cache=tmp / "cache")
        result, log = tmp / f"{name}_result{pid}.npz", tmp / f"{name}_{pid}.log"
        argv = [sys.executable, str(HERE), str(model), str(tmp / f"{name}_out{pid}"), str(tmp / f"{name}_out0"),
                str(result)]
        _spawn(procs, argv, env, log)
        runs.append((result, log))
    return runs


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process's finished children so far."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _load(path: Path) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


# =========================================================================== the tests


def test_importing_the_entry_points_leaves_the_backend_alone():
    """jax.distributed must start before the XLA backend exists: importing a command (and
    parsing its flags) must not create it (module-level jnp arrays, eager jax calls)."""
    code = ("import jax._src.xla_bridge as xb\n"
            "from experiments import evaluate, generate, ppo\n"
            "from mcia.cli import parse_config\n"
            "parse_config(ppo.MainConfig, ['--envs', '2']); parse_config(evaluate.EvaluateConfig, ['--seeds', '4'])\n"
            "print(xb.backends_are_initialized())\n")
    proc = subprocess.run([sys.executable, "-c", code], env=_env(1), cwd=ROOT, capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert proc.stdout.strip().splitlines()[-1] == "False", "an import initialised JAX's backend"


def test_peer_timeout_setting_is_checked_before_starting():
    from mcia import sharding

    full = {"JAX_COORDINATOR_ADDRESS": "127.0.0.1:1", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "0"}
    with pytest.raises(ValueError, match="MCIA_PEER_TIMEOUT='soon' is not an integer"):
        sharding.maybe_initialize_distributed(dict(full, MCIA_PEER_TIMEOUT="soon"))
    with pytest.raises(ValueError, match="MCIA_PEER_TIMEOUT=0: expected seconds >= 1"):
        sharding.maybe_initialize_distributed(dict(full, MCIA_PEER_TIMEOUT="0"))


@pytest.fixture(scope="module")
def background(tmp_path_factory):
    """The two scenarios that mostly wait (the late join sleeps GLOO_JOIN_S + 8 s, the Ctrl-C
    loop idles between tiny all-reduces), started in threads before the workers of ``runs`` so that
    their waiting overlaps the workers' compiling instead of adding to the file's time.
    -> {name: future of the scenario's outcome}; a scenario's failure is raised by its test."""
    tmp = tmp_path_factory.mktemp("background")
    pool = concurrent.futures.ThreadPoolExecutor(max_workers=2)
    futures = {"late": pool.submit(_late_scenario, tmp), "interrupted": pool.submit(_interrupted_scenario, tmp)}
    yield futures
    pool.shutdown(wait=True)  # every scenario ends within its own timeouts (its children are killed at its end)


@pytest.fixture(scope="module")
def runs(tmp_path_factory, background):
    tmp = tmp_path_factory.mktemp("multihost")
    model = _tiny_model(tmp / "tiny.msgpack")
    t0, c0 = time.monotonic(), _cpu_s()
    with _children() as procs:  # both at once: three processes on the shared cores
        runs = _start_worker(procs, tmp, model, "two", 2) + _start_worker(procs, tmp, model, "one", 1)
        codes = _wait(procs, RUN_TIMEOUT_S, [log for _, log in runs])
    for code, (_, log) in zip(codes, runs):
        if code:
            pytest.fail(f"worker {log.name} failed ({code}):\n{_story([log], 4000)}")
    print(f"\nworkers (two processes and the one-process reference at once): {time.monotonic() - t0:.1f} s, "
          f"{_cpu_s() - c0:.1f} CPU s")
    results = [_load(result) for result, _ in runs]
    return {"tmp": tmp, "model": model, "two": results[:2], "one": results[2]}


def test_two_processes_joined(runs):
    for pid, r in enumerate(runs["two"]):
        assert int(r["process_index"]) == pid and int(r["process_count"]) == 2
        assert int(r["devices"]) == 2 and int(r["local_devices"]) == 1
        assert not bool(r["backend_before_main"]), "the backend was up before jax.distributed started"
    one = runs["one"]
    assert int(one["process_count"]) == 1 and int(one["devices"]) == 2


def test_ppo_two_processes_equal_one_process(runs):
    one, (p0, p1) = runs["one"], runs["two"]
    keys = [k for k in one if k.startswith(("planner/", "curve/", "result/"))]
    assert any(k.startswith("planner/") for k in keys) and "curve/mean_reward" in keys
    assert one["curve/update"].tolist() == [1.0, 2.0], "two updates were trained"
    for k in keys:
        np.testing.assert_allclose(p0[k], one[k], rtol=RTOL, atol=ATOL, err_msg=k)
    # The files are process 0's; the evaluation each process computed and returned is the same.
    for k in [k for k in keys if k.startswith("result/")]:
        np.testing.assert_array_equal(p1[k], p0[k], err_msg=k)
    assert float(one["adam_first_moment_max"]) > 0.0, "no gradient reached the planner: the comparison is vacuous"
    assert float(one["result/random_regroup_share"]) > 0.0, "no unit re-grouped: the policies' returns are all one"


def test_only_process_0_writes(runs):
    tmp = runs["tmp"]
    written = sorted(p.name for p in (tmp / "two_out0").iterdir())
    assert written == ["checkpoint.msgpack", "learning_curve.csv", "learning_curve.png", "planner.msgpack",
                       "result.json"], written
    assert list((tmp / "two_out1").iterdir()) == [], "process 1 wrote files"


def test_scene_two_processes_equal_one_process(runs):
    one, (p0, p1) = runs["one"], runs["two"]
    keys = [k for k in one if k.startswith("scene/")]
    assert "scene/positions" in keys and one["scene/positions"].shape[1] == 8  # [clips, characters, ...]
    assert np.abs(one["scene/positions"]).max() > 0.1, "no motion: the comparison would be vacuous"
    assert (one["scene/partner"][1] != one["scene/partner"][0]).any(), "no re-grouping: a weaker comparison"
    for k in keys:
        np.testing.assert_allclose(p0[k], one[k], rtol=RTOL, atol=ATOL, err_msg=k)
        np.testing.assert_array_equal(p1[k], p0[k], err_msg=k)


def test_evaluation_two_processes_equal_one_process(runs):
    one, (p0, p1) = runs["one"], runs["two"]
    keys = [k for k in one if k.startswith("eval/")]
    hip = one["eval/['hip_distance']"]
    assert hip.shape[0] == 2 and np.all(np.isfinite(hip)) and hip.std() > 0  # [seeds, ...]
    assert one["eval/['regroup_count']"].sum() > 0, "no unit re-grouped"
    for k in keys:
        np.testing.assert_allclose(p0[k], one[k], rtol=RTOL, atol=ATOL, err_msg=k)
        np.testing.assert_array_equal(p1[k], p0[k], err_msg=k)


def test_killed_process_ends_the_run(runs):
    """``python -m experiments.ppo`` in two processes with one --out; process 1 is killed once
    process 0 has started training (its progress bar is up: calibration done, the training program
    next, whose first collective needs process 1); process 0 must stop with an error within
    KILL_BOUND_S. (Waiting for the first checkpoint instead cost ~25 s more: process 1 compiles
    everything again, because JAX's CPU cache key holds the process's own topology and only
    process 0 writes the cache, so process 1 never reads the workers' programs.)"""
    tmp, port = runs["tmp"], _free_port()
    out = tmp / "killed"
    argv = [sys.executable, "-m", "experiments.ppo", *MAIN_FLAGS, "--model", str(runs["model"]), "--out", str(out),
            "--num-updates", "1000"]
    logs = [tmp / f"killed_{pid}.log" for pid in range(2)]
    t_start, c_start = time.monotonic(), _cpu_s()
    with _children() as procs:
        for pid in range(2):
            _spawn(procs, argv, _env(1, port, pid, tmp / "cache"), logs[pid])
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while not TRAINING_BAR.search(logs[0].read_text()):
            if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                pytest.fail(f"the run did not start training (exit codes {[p.poll() for p in procs]}):\n"
                            + _story(logs))
            time.sleep(0.2)
        print(f"\nprocess 0 started training {time.monotonic() - t_start:.1f} s after the start")
        os.killpg(procs[1].pid, signal.SIGKILL)
        t_kill = time.monotonic()
        code = _wait(procs[:1], KILL_BOUND_S, logs[:1])[0]
        took = time.monotonic() - t_kill
    text = logs[0].read_text()
    print(f"process 0 stopped {took:.1f} s after process 1 was killed (exit {code}); {_cpu_s() - c_start:.1f} CPU s")
    assert code != 0, "the survivor exited 0 after losing its peer"
    assert "error:" in text or "Terminating process" in text, text[-3000:]
    assert "Gloo" in text or "heartbeat" in text or "another task died" in text, text[-3000:]
    assert not (out / "result.json").exists(), "a run that lost a process reported a result"


def _interrupted_scenario(tmp: Path) -> tuple[list[int], float, list[str]]:
    """Two collective loops; SIGINT to process 1 once it is ready. -> (exit codes, seconds from the
    signal until both stopped, the logs' texts)."""
    port, logs = _free_port(), [tmp / f"loop_{pid}.log" for pid in range(2)]
    with _children() as procs:
        for pid in range(2):
            _spawn(procs, [sys.executable, str(HERE), "loop"], _env(1, port, pid), logs[pid])
        deadline = time.monotonic() + RUN_TIMEOUT_S
        while "ready" not in logs[1].read_text():
            if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                pytest.fail("the collective loop did not start:\n" + _story(logs))
            time.sleep(0.2)
        os.kill(procs[1].pid, signal.SIGINT)
        t_stop = time.monotonic()
        codes = _wait(procs, KILL_BOUND_S, logs)
        took = time.monotonic() - t_stop
    return codes, took, [log.read_text() for log in logs]


def test_interrupted_process_ends_the_run(background):
    """Ctrl-C (SIGINT) in one process: it stops at the exit barrier while the other waits in a
    collective for it, a deadlock until the shutdown timeout (MCIA_PEER_TIMEOUT) ends both.
    A small collective loop (``_loop``), not the whole job: the mechanism is the distributed start's.
    The loop restores Python's SIGINT handler: a suite started in the background by a
    non-interactive shell passes an ignored SIGINT down to every child (Ctrl-C cannot reach such
    a process at all), which made this test fail there with both loops running to the end.
    Runs in the background while the workers of ``runs`` compile (:func:`background`)."""
    codes, took, (log0, log1) = background["interrupted"].result()
    print(f"\nboth processes stopped {took:.1f} s after SIGINT to process 1 (exit {codes})")
    assert all(code != 0 for code in codes), codes
    assert "KeyboardInterrupt" in log1
    assert "done" not in log0, "process 0 finished its loop without its peer"


GLOO_JOIN_S = 30  # gloo waits this long (hard-coded) for the others when it makes a communicator


def _late_scenario(tmp: Path) -> tuple[list[int], list[str], str]:
    """Process 1 reaches its first collective GLOO_JOIN_S + 8 s after process 0. -> (exit codes,
    the logs' texts, their story for a failure message)."""
    port, logs = _free_port(), [tmp / f"late_{pid}.log" for pid in range(2)]
    with _children() as procs:
        for pid in range(2):
            _spawn(procs, [sys.executable, str(HERE), "late"], _env(1, port, pid), logs[pid])
        codes = _wait(procs, RUN_TIMEOUT_S, logs)
    return codes, [log.read_text() for log in logs], _story(logs)


def test_late_first_collective_joins(background):
    """Process 1 reaches its first collective GLOO_JOIN_S + 8 s after process 0 (a slow compile:
    one process reads the compilation cache, the other compiles). ``make_mesh`` connects the
    collectives while both are at the same line, so the late one still joins (without it,
    process 0 dies with "Gloo context initialization failed"). Runs in the background while the
    workers of ``runs`` compile (:func:`background`)."""
    codes, texts, story = background["late"].result()
    assert codes == [0, 0], story
    for text in texts:
        assert "joined [2.0, 2.0]" in text, story


# =========================================================================== the worker


def _late() -> None:
    """make_mesh, then process 1 waits GLOO_JOIN_S + 8 s before the first collective of the job."""
    from mcia import sharding

    sharding.maybe_initialize_distributed()
    import jax
    import jax.numpy as jnp

    mesh = sharding.make_mesh()
    if jax.process_index() == 1:
        time.sleep(GLOO_JOIN_S + 8)
    x = jax.make_array_from_process_local_data(sharding.batch_sharding(mesh), np.ones((1,), np.float32))
    total = jax.jit(lambda x: jnp.sum(x) * jnp.ones(2), out_shardings=sharding.replicated(mesh))
    print("joined", sharding.to_host(total(x)).tolist(), flush=True)


def _loop() -> None:
    """Start jax.distributed and run a cross-process all-reduce every 0.1 s for a minute."""
    signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C raises, even if the launcher ignored it
    from mcia import sharding

    sharding.maybe_initialize_distributed()
    import jax
    import jax.numpy as jnp

    mesh = sharding.make_mesh()
    x = jax.make_array_from_process_local_data(sharding.batch_sharding(mesh), np.ones((1,), np.float32))
    total = jax.jit(lambda x: jnp.sum(x) * jnp.ones(2), out_shardings=sharding.replicated(mesh))
    assert sharding.to_host(total(x)).tolist() == [2.0, 2.0]
    print("ready", flush=True)
    for _ in range(600):
        sharding.to_host(total(x))
        time.sleep(0.1)
    print("done", flush=True)


def _worker(model_path: str, out: str, written_dir: str, result_path: str) -> None:
    import jax._src.xla_bridge as xb

    from experiments import (
        ppo as main_ppo,  # the whole command imported, as `python -m` does
    )

    saved = {"backend_before_main": xb.backends_are_initialized()}
    result = main_ppo.main(MAIN_FLAGS + ["--model", model_path, "--out", out, "--num-updates", "2"])

    import jax

    from mcia import checkpoint, sharding
    from mcia.diffusion import pretrained
    from mcia.diffusion.sampler import SamplerConfig
    from mcia.evaluation import episodes as EV
    from mcia.interaction import scene as SC
    from mcia.interaction import space as S

    saved.update(process_index=jax.process_index(), process_count=jax.process_count(), devices=len(jax.devices()),
                 local_devices=len(jax.local_devices()))
    saved.update({f"result/{k}": v for k, v in result.items() if isinstance(v, (int, float)) and k not in TIMING_KEYS})
    written = Path(written_dir)  # what process 0 wrote, read back by every process (same filesystem)
    planner, _ = checkpoint.load(written / "planner.msgpack")
    leaves = jax.tree_util.tree_leaves(planner)
    saved.update({f"planner/{i}": np.asarray(x) for i, x in enumerate(leaves)})
    ckpt, meta = checkpoint.load(written / "checkpoint.msgpack")
    for name in ("update", "mean_reward", "r_div", "r_smooth"):
        saved[f"curve/{name}"] = np.asarray([row[name] for row in meta["rows"]], np.float64)
    moments = [np.abs(np.asarray(x)).max() for path, x in jax.tree_util.tree_leaves_with_path(ckpt)
               if "mu" in jax.tree_util.keystr(path)]
    saved["adam_first_moment_max"] = max(moments) if moments else 0.0  # 0: no gradient ever reached the planner

    model = pretrained.load_model(model_path)
    net = model.net()
    mesh = sharding.make_mesh()
    cfg = S.SpaceConfig(observed=4, new=6, seam_blend=6, order="parallel", first_clip_steps=0, sampler=SamplerConfig(num_steps=1))
    # (b) a scene of 8 characters (2 planning units, one per device): two clips, random re-groupings.
    scene, _ = jax.jit(SC.start_scene, static_argnums=(2, 3))(net, jax.random.PRNGKey(0), 8, cfg)
    roll = jax.jit(lambda n, k, s: SC.rollout(n, k, s, 2, SC.random_policy, cfg, mesh=mesh, reach_m=REACH_M))
    end, clips = sharding.to_host(roll(net, jax.random.PRNGKey(1), scene))
    saved.update({"scene/positions": clips.positions, "scene/partner": clips.partner, "scene/window": end.window})
    # (c) the batched evaluation: 2 seeds of 8-character episodes, the seeds split over the mesh.
    evaluate = EV.make_evaluator(8, 2, SC.random_policy, cfg, half=2, mesh=mesh, reach_m=REACH_M)
    metrics = sharding.to_host(evaluate(net, jax.random.split(jax.random.PRNGKey(7), 2)))
    saved.update({f"eval/{jax.tree_util.keystr(path)}": np.asarray(x)
                  for path, x in jax.tree_util.tree_leaves_with_path(metrics._asdict())})
    np.savez(result_path, **{k: np.asarray(v) for k, v in saved.items()})


if __name__ == "__main__":
    {"loop": _loop, "late": _late}.get(sys.argv[1], lambda: _worker(*sys.argv[1:5]))()
