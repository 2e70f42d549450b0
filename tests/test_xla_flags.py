"""The XLA:CPU workaround set on import (``mcia.YNN_WORKAROUND_FLAG``): added for jaxlib 0.10.x,
a user's own choice of YNN fusion types left alone, and the flag accepted by the installed XLA
(an unknown flag in XLA_FLAGS aborts the backend's start). The crash it avoids is exercised by
tests/test_multihost.py's workers (the Jacobi order vmapped over units, a tiny model), which
segfaulted inside YNNPACK on an AVX2 CPU without it."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import mcia

ROOT = Path(__file__).resolve().parents[1]


def test_flag_added_for_jaxlib_010_only():
    flag = mcia.YNN_WORKAROUND_FLAG
    assert mcia.xla_flags_with_workaround("", "0.10.2") == flag
    assert mcia.xla_flags_with_workaround("--xla_force_host_platform_device_count=2", "0.10.0") == (
        f"--xla_force_host_platform_device_count=2 {flag}")
    assert mcia.xla_flags_with_workaround("", "0.11.0") == ""
    assert mcia.xla_flags_with_workaround("--a=1", "") == "--a=1"  # no jaxlib metadata


def test_users_own_ynn_choice_is_kept():
    mine = "--xla_cpu_experimental_ynn_fusion_type=dot"
    assert mcia.xla_flags_with_workaround(mine, "0.10.2") == mine


def test_installed_xla_accepts_the_flags_mcia_sets():
    code = ("import os, mcia, jax.numpy as jnp\n"
            "print(os.environ.get('XLA_FLAGS', ''))\n"
            "print(float(jnp.sum(jnp.arange(4.0))))\n")
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    env.update(JAX_PLATFORMS="cpu", PYTHONPATH=str(ROOT))
    proc = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True, text=True,
                          timeout=120, check=False)
    assert proc.returncode == 0, proc.stderr[-3000:]
    flags, total = proc.stdout.strip().splitlines()[-2:]
    expected = mcia.xla_flags_with_workaround("", mcia._jaxlib_version())
    assert flags == expected and total == "6.0"
