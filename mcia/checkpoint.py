"""Checkpoints: a pytree of arrays plus a JSON header, written atomically.

One file per checkpoint (flax msgpack), so a crash mid-write never leaves a half checkpoint:
the file is written beside its target and renamed into place.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import serialization


def save(path: str | os.PathLike, tree: Any, meta: dict | None = None) -> Path:
    """Write ``tree`` (any pytree of arrays) and a JSON-serialisable ``meta`` to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = serialization.to_state_dict(jax.device_get(tree))
    payload = serialization.msgpack_serialize(
        {"meta": json.dumps(meta or {}), "tree": jax.tree_util.tree_map(np.asarray, state)}
    )
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".tmp")
    with os.fdopen(fd, "wb") as f:
        f.write(payload)
    os.chmod(tmp, 0o644)  # mkstemp makes it private; a checkpoint is an ordinary file
    os.replace(tmp, path)
    return path


def load(path: str | os.PathLike, target: Any = None) -> tuple[Any, dict]:
    """Read a checkpoint. With ``target`` (a pytree of the same structure) the arrays are put
    back into that structure; without it the raw nested dict is returned. -> (tree, meta)."""
    path = Path(path)
    try:
        raw = serialization.msgpack_restore(path.read_bytes())
        meta = json.loads(raw["meta"])
        state = raw["tree"]
    except FileNotFoundError:
        raise
    except Exception as e:  # msgpack raises several types on damaged files
        raise ValueError(f"{path}: not a readable mcia checkpoint ({type(e).__name__}: {e})") from e
    if target is None:
        return state, meta
    try:
        tree = serialization.from_state_dict(target, state)
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: checkpoint does not match the expected structure: {e}") from e
    return tree, meta
