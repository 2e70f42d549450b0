"""Speed of the DDIM sampler on this CPU.

    python -m benchmarks.sampler [--batches 1 8 32] [--intergen-batches 1 8] [--no-sweep]

For the default model (the built-in one when it is installed, else ``DenoiserConfig`` CPU
default with random parameters) and the InterGen preset (random parameters), at each batch:
the compile time of the jitted, vmapped sampler (``pretrained.sample_batch``), windows per
second with the default DDIM steps, and the achieved GFLOP/s (``flops_per_forward`` × steps ×
batch, ×2 with CFG, / time) next to a 2048² float32 matmul measured in this process with JAX
and with numpy. The InterGen preset runs batch 1 and 8 by default: batch 32 takes minutes a
run on two cores (pass ``--intergen-batches 1 8 32`` to measure it).

The sweep (``--sweep``, on by default) runs the default model at batch 8 once per XLA CPU option
or thread setting, each in a fresh subprocess (XLA reads ``XLA_FLAGS`` once, at start-up, and
aborts on a flag it does not know, so each candidate is tried alone; a rejected one is
reported, not fatal), and prints windows/s for each. What was measured and adopted is in
``docs/DECISIONS.md`` ("Sampler speed on the CPU"). In short (2 vCPUs of a Sapphire Rapids
Xeon, jaxlib 0.10.2, shared with a training run): the sampler reaches 0.7-0.9 of the matmul
rate at batch 8; no XLA option was faster than the spread between identical baseline runs
(6.1-9.6 windows/s), YNNPACK dot fusion was consistently slower, so XLA's defaults are kept.
The gap to the matmul rate is attention (small batched dots), LayerNorm/softmax/GELU and the
AdaLN mat-vecs; the dense layers themselves run at the matmul rate.

Prints, last, one JSON line: ``default_batch8_windows_per_s``, ``default_batch8_flops_ratio``
(achieved / JAX matmul), ``default_batch8_flops_ratio_numpy``, the same with ``intergen_``,
compile times, and the sweep.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from typing import Optional

import numpy as np

from mcia.diffusion.sampler import SamplerConfig

# Each candidate: (name, extra XLA_FLAGS, extra arguments: a command prefix such as taskset,
# and/or worker flags starting with --). Flag names checked against this jaxlib (0.10.2) with
# `strings libjax_common.so | grep xla_cpu_`; each was also checked to be accepted (an unknown
# flag or enum value makes XLA abort at start-up).
SWEEP: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("baseline", "", ()),
    ("fast_math", "--xla_cpu_enable_fast_math=true", ()),
    ("single_thread_eigen", "--xla_cpu_multi_thread_eigen=false", ()),
    ("vector_width_512", "--xla_cpu_prefer_vector_width=512", ()),
    ("xnnpack", "--xla_cpu_use_xnnpack=true", ()),
    ("xnn_graph_fusion", "--xla_cpu_experimental_xnn_graph_fusion_mode=XNN_GRAPH_FUSION_MODE_GREEDY", ()),
    ("onednn", "--xla_cpu_use_onednn=true", ()),
    ("one_core", "", ("taskset", "-c", "0")),
    ("baseline_again", "", ()),  # the spread of the two baselines is the noise floor
    # Also measured and dropped from the default sweep (never better than the baseline, see
    # docs/DECISIONS.md): --xla_cpu_max_isa=AVX2, --xla_cpu_experimental_ynn_fusion_type=dot,
    # --xla_cpu_experimental_xnn_fusion_type=dot, --xla_cpu_experimental_onednn_fusion_type=dot,
    # --xla_cpu_use_thunk_runtime=false (ignored: "no longer supported" in jaxlib 0.10.2), and
    # --xla_force_host_platform_device_count=2 with the batch sharded over the two devices (--shard).
)


@dataclass(frozen=True)
class BenchConfig:
    """Mirrored one to one on the command line."""

    model: Optional[str] = None  # a model.msgpack for the "default" row; None = built-in if present
    batches: tuple[int, ...] = (1, 8, 32)  # batch sizes of the default model
    intergen_batches: tuple[int, ...] = (1, 8)  # batch sizes of the InterGen-sized model
    sampler: SamplerConfig = SamplerConfig()  # the sampler timed (its DDIM steps, CFG scale)
    frames: int = 40  # window length (the default model's training window)
    repeats: int = 2  # timed runs per point (best is reported)
    matmul_size: int = 2048  # side of the reference float32 matmul
    sweep: bool = True  # also time XLA CPU options, each in a fresh process
    sweep_repeats: int = 2  # timed runs per XLA option
    sweep_timeout_s: int = 120  # seconds an XLA option may take before it is skipped
    shapes: bool = True  # print the matmul shapes of the default model at batch 8
    worker: bool = False  # internal: one sweep point, prints a JSON line
    shard: bool = False  # internal (worker): split the batch over all host devices
    seed: int = 0  # PRNG seed (same seed, same result)


# ----------------------------------------------------------------------------- pieces


def matmul_gflops(n: int, repeats: int = 3) -> dict:
    """GFLOP/s of an ``[n, n] @ [n, n]`` float32 matmul with JAX (jitted) and numpy; best of ``repeats``."""
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    a, b = rng.standard_normal((n, n), np.float32), rng.standard_normal((n, n), np.float32)
    ja, jb = jnp.asarray(a), jnp.asarray(b)
    mm = jax.jit(jnp.matmul)
    mm(ja, jb).block_until_ready()
    flops = 2.0 * n**3

    def best(fn) -> float:
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            fn()
            times.append(time.perf_counter() - t)
        return flops / min(times) / 1e9

    return {
        "jax": best(lambda: mm(ja, jb).block_until_ready()),
        "numpy": best(lambda: a @ b),
    }


def default_model(path: Optional[str]):
    """(name, TwoCharacterModel): the given or built-in model, else the CPU default, random."""
    from mcia.diffusion import pretrained
    from mcia.diffusion.denoiser import DenoiserConfig

    if path is not None:
        return f"model {path}", pretrained.load_model(path)
    if pretrained.DEFAULT_MODEL_PATH.is_file():
        return "built-in model", pretrained.load_default()
    return "CPU default config, random parameters", random_model(DenoiserConfig.cpu_default(num_motion_types=1))


def random_model(config):
    """A :class:`TwoCharacterModel` of ``config`` with random (trained-like, non-zero) parameters."""
    import jax

    from mcia import representation as rep
    from mcia.diffusion import pretrained
    from mcia.diffusion.denoiser import init_params

    params = init_params(config, jax.random.PRNGKey(0))
    leaves, tree = jax.tree_util.tree_flatten(params)
    keys = jax.random.split(jax.random.PRNGKey(1), len(leaves))
    # Zero-initialised layers would make the network's output constant; perturb like training does.
    leaves = [leaf + 0.02 * jax.random.normal(k, leaf.shape) for leaf, k in zip(leaves, keys)]
    stats = rep.NormStats(np.zeros(config.feature_dim, np.float32), np.ones(config.feature_dim, np.float32))
    return pretrained.make_model(config, jax.tree_util.tree_unflatten(tree, leaves), stats, ("salsa",))


def sampler_point(model, batch: int, config: BenchConfig, repeats: int, keep_compiled: bool = False) -> dict:
    """Compile and time ``sample_batch`` for ``batch`` unconditional windows."""
    import jax
    import jax.numpy as jnp

    from mcia.diffusion import pretrained
    from mcia.diffusion.denoiser import flops_per_forward

    sampler = pretrained.resolve_sampler(model, config.sampler)
    keys = jax.random.split(jax.random.PRNGKey(config.seed), batch)
    shape = (batch, 2, config.frames, model.config.feature_dim)
    observed, mask = jnp.zeros(shape), jnp.zeros(shape[:-1] + (1,))
    if config.shard and len(jax.devices()) > 1:
        from jax.sharding import Mesh, NamedSharding, PartitionSpec

        split = NamedSharding(Mesh(np.array(jax.devices()), ("batch",)), PartitionSpec("batch"))
        keys, observed, mask = (jax.device_put(a, split) for a in (keys, observed, mask))
    t = time.perf_counter()
    compiled = pretrained.sample_batch.lower(model, keys, observed, mask, 0, config=sampler).compile()
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(compiled(model, keys, observed, mask, 0))
        times.append(time.perf_counter() - t)
        if times[-1] > 5.0:  # a long run is its own average; repeating it only costs minutes
            break
    seconds = min(times)
    calls = 2 if config.sampler.cfg_scale != 1.0 else 1
    flops = flops_per_forward(model.config, config.frames) * config.sampler.num_steps * batch * calls
    point = {
        "batch": batch,
        "compile_s": round(compile_s, 2),
        "seconds": round(seconds, 3),
        "windows_per_s": round(batch / seconds, 3),
        "gflops": round(flops / seconds / 1e9, 1),
    }
    if keep_compiled:
        point["_compiled"] = compiled
    return point


def matmul_shapes(compiled) -> list[str]:
    """The dots of a compiled sampler, grouped by layer kind: ``"[640,768] self_qkv x4"``."""
    counts: dict[tuple[str, str], int] = defaultdict(int)
    for line in compiled.as_text().splitlines():
        m = re.search(r"= f32\[([\d,]*)\][^ ]* dot\(", line)
        if not m:
            continue
        name = re.search(r'op_name="[^"]*?/([A-Za-z_]+(?:/modulation)?)/dot_general', line)
        if name is None:
            kind = "attention (scores, weights@v)" if "lhs_batch_dims" in line else "timestep MLP (not batched)"
        else:
            kind = name.group(1).replace("/modulation", " AdaLN modulation")
        counts[(f"[{m.group(1)}]", kind)] += 1
    return [f"{shape} {kind} x{n}" for (shape, kind), n in sorted(counts.items(), key=lambda kv: kv[0][1])]


def run_sweep(config: BenchConfig) -> list[dict]:
    """One subprocess per candidate; windows/s of the default model at batch 8."""
    rows = []
    base_flags = os.environ.get("XLA_FLAGS", "")
    argv = ["--worker", "--ddim-steps", str(config.sampler.num_steps), "--frames", str(config.frames),
            "--cfg-scale", str(config.sampler.cfg_scale), "--repeats", str(config.sweep_repeats),
            "--matmul-size", str(config.matmul_size)]
    if config.model:
        argv += ["--model", config.model]
    for name, flags, extra in SWEEP:
        env = dict(os.environ, XLA_FLAGS=f"{base_flags} {flags}".strip())
        prefix = tuple(a for a in extra if not a.startswith("--"))
        cmd = [*prefix, sys.executable, "-m", "benchmarks.sampler", *argv, *(a for a in extra if a.startswith("--"))]
        try:
            done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=config.sweep_timeout_s)
        except subprocess.TimeoutExpired:
            rows.append({"name": name, "flags": flags, "error": f"timed out after {config.sweep_timeout_s} s"})
            print(f"  {name:22s} timed out", flush=True)
            continue
        if done.returncode != 0:
            tail = [line for line in (done.stderr or done.stdout).splitlines() if line.strip()]
            reason = next((line for line in tail if "nknown flag" in line or "rror" in line), tail[-1] if tail else "")
            rows.append({"name": name, "flags": flags, "error": f"rc {done.returncode}: {reason.strip()[:200]}"})
            print(f"  {name:22s} rejected ({reason.strip()[:120]})", flush=True)
            continue
        result = json.loads(done.stdout.strip().splitlines()[-1])
        rows.append({"name": name, "flags": " ".join([flags, *extra]).strip(), **result})
        print(f"  {name:22s} {result['windows_per_s']:7.2f} windows/s  (matmul {result['jax_matmul_gflops']:6.1f} "
              f"GFLOP/s, compile {result['compile_s']:.1f} s)", flush=True)
    return rows


# ----------------------------------------------------------------------------- main


def worker(config: BenchConfig) -> dict:
    _, model = default_model(config.model)
    point = sampler_point(model, 8, config, config.repeats)
    matmul = matmul_gflops(config.matmul_size)
    return {"windows_per_s": point["windows_per_s"], "compile_s": point["compile_s"],
            "gflops": point["gflops"], "jax_matmul_gflops": round(matmul["jax"], 1)}


def main(argv: list[str] | None = None) -> dict:
    from mcia.cli import parse_config

    config = parse_config(BenchConfig, argv, description=__doc__, aliases={"steps": "ddim-steps"})
    if config.worker:
        result = worker(config)
        print(json.dumps(result))
        return result

    import jax

    from mcia.diffusion.denoiser import DenoiserConfig, count_params, flops_per_forward

    start = time.time()
    print(f"jax {jax.__version__}, {os.cpu_count()} CPUs, XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}, "
          f"{config.sampler.num_steps} DDIM steps, {config.frames} frames, cfg_scale {config.sampler.cfg_scale}", flush=True)
    matmul_before = matmul_gflops(config.matmul_size)
    print(f"matmul {config.matmul_size}²: JAX {matmul_before['jax']:.1f} GFLOP/s, numpy {matmul_before['numpy']:.1f} GFLOP/s",
          flush=True)

    name, default = default_model(config.model)
    intergen = random_model(DenoiserConfig.intergen_preset(num_motion_types=1))
    models = {"default": (name, default, config.batches), "intergen": ("InterGen preset, random parameters",
                                                                         intergen, config.intergen_batches)}
    results: dict[str, list[dict]] = {}
    shapes: list[str] = []
    for key, (label, model, batches) in models.items():
        gflop = flops_per_forward(model.config, config.frames) / 1e9
        print(f"{key}: {label}; width {model.config.width}, {model.config.blocks} blocks, "
              f"{count_params(model.params) / 1e6:.1f}M parameters, {gflop:.2f} GFLOP a forward pass", flush=True)
        results[key] = []
        for batch in batches:
            point = sampler_point(model, batch, config, config.repeats, keep_compiled=key == "default" and batch == 8)
            compiled = point.pop("_compiled", None)
            if compiled is not None and config.shapes:
                shapes = matmul_shapes(compiled)
            results[key].append(point)
            print(f"  batch {batch:3d}: compile {point['compile_s']:6.2f} s, {point['windows_per_s']:8.2f} windows/s, "
                  f"{point['gflops']:6.1f} GFLOP/s", flush=True)
        if 32 not in batches:
            flag = "--batches" if key == "default" else f"--{key}-batches"
            print(f"  batch 32 not measured for {key} (minutes on this CPU; add it with {flag})")
    matmul_after = matmul_gflops(config.matmul_size)
    # The larger of the two readings: the ratio is not flattered by a slow moment of the matmul.
    reference = {k: max(matmul_before[k], matmul_after[k]) for k in ("jax", "numpy")}
    print(f"matmul again: JAX {matmul_after['jax']:.1f}, numpy {matmul_after['numpy']:.1f} GFLOP/s", flush=True)
    if shapes:
        print("matmuls of the default model at batch 8 (vmap folds the batch into M = batch x 2 persons x frames):")
        for line in shapes:
            print("   ", line)

    sweep = []
    if config.sweep:
        print("XLA options, default model at batch 8, one subprocess each:", flush=True)
        sweep = run_sweep(config)

    summary: dict = {
        "jax_matmul_gflops": round(reference["jax"], 1),
        "numpy_matmul_gflops": round(reference["numpy"], 1),
        "steps": config.sampler.num_steps,
        "frames": config.frames,
        "default_model": name,
    }
    for key, points in results.items():
        for p in points:
            b = p["batch"]
            summary[f"{key}_batch{b}_windows_per_s"] = p["windows_per_s"]
            summary[f"{key}_batch{b}_compile_s"] = p["compile_s"]
            summary[f"{key}_batch{b}_gflops"] = p["gflops"]
            summary[f"{key}_batch{b}_flops_ratio"] = round(p["gflops"] / reference["jax"], 3)
            summary[f"{key}_batch{b}_flops_ratio_numpy"] = round(p["gflops"] / reference["numpy"], 3)
    if sweep:
        summary["sweep_windows_per_s"] = {r["name"]: r.get("windows_per_s", r.get("error")) for r in sweep}
    summary["seconds"] = round(time.time() - start, 1)
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    from mcia.cli import run_main

    run_main(main)
