"""Batch axes over devices: a 1-D ``jax.sharding.Mesh`` named ``"batch"``.

The method's batch axes — environments in PPO, planning units in a scene, seeds in an
evaluation — are independent given their inputs, so each is split over the devices of a mesh
(``NamedSharding`` with ``PartitionSpec("batch")`` on the leading axis) while parameters and
optimiser state are replicated. Sharding changes where values live, never what they are: a
sharded program computes what the single-device one does (up to the order of float reductions).

Several hosts: :func:`maybe_initialize_distributed` starts ``jax.distributed`` when the usual
environment variables say the process is one of several; then ``jax.devices()`` (and so
:func:`make_mesh`) spans every host's devices. One process per host, the same command on each.

The mesh's axis is ``AxisType.Auto`` (XLA propagates shardings from the constraints placed
here): ``jax.make_mesh`` defaults to explicit axes, under which ``vmap``-ed code would need
sharding-aware types throughout.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import numpy as np
from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec

BATCH = "batch"  # the mesh's one axis name

# Explicit multi-process settings: (preferred name, alternative name) for each of the three.
COORDINATOR_VARS = ("JAX_COORDINATOR_ADDRESS", "COORDINATOR_ADDRESS")  # "host:port" of process 0
NUM_PROCESSES_VARS = ("JAX_NUM_PROCESSES", "NUM_PROCESSES")
PROCESS_ID_VARS = ("JAX_PROCESS_ID", "PROCESS_ID")
# 1: call jax.distributed.initialize() with JAX's own cluster detection (Cloud TPU pod slices,
# Kubernetes jobs, ...); 0: never detect a launcher (independent single-process srun tasks).
REQUEST_VAR = "MCIA_DISTRIBUTED"
# Seconds after which a silent process counts as dead (heartbeats) and a process that stopped
# waits no longer for the others (shutdown): past it the run ends with JAX's error, not a hang.
PEER_TIMEOUT_VAR, PEER_TIMEOUT_DEFAULT_S = "MCIA_PEER_TIMEOUT", 100
# Seconds every process waits at the barrier of :func:`make_mesh` for the slowest to get there
# (loading data, building a model): a dead peer is caught sooner, by the heartbeats.
MESH_BARRIER_S = 1800
# Cluster launchers JAX detects by itself; they start distributed JAX only with more than one task.
SLURM_VARS = ("SLURM_JOB_ID", "SLURM_STEP_NODELIST", "SLURM_NTASKS", "SLURM_PROCID", "SLURM_LOCALID")
OMPI_VARS = ("OMPI_MCA_orte_hnp_uri", "OMPI_COMM_WORLD_SIZE", "OMPI_COMM_WORLD_RANK")


def _first_set(names: tuple[str, ...], environ) -> tuple[str, str] | None:
    for name in names:
        if environ.get(name):
            return name, environ[name]
    return None


def _int_var(found: tuple[str, str]) -> int:
    name, value = found
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"environment variable {name}={value!r} is not an integer") from None


def distributed_settings(environ=None) -> dict | None:
    """What :func:`maybe_initialize_distributed` would do, read from ``environ`` (default
    ``os.environ``) without starting anything.

    -> None (a single process), or ``{"method": "explicit", "coordinator_address": ...,
    "num_processes": ..., "process_id": ...}``, or ``{"method": "slurm" | "ompi" | "requested"}``
    (JAX reads the cluster's variables itself). Raises ValueError on a half-set configuration:
    some of the explicit variables but not all three, a non-integer count or id, an id out of
    range, or a launcher's task count without its rank.
    """
    environ = os.environ if environ is None else environ
    explicit = {"coordinator_address": _first_set(COORDINATOR_VARS, environ),
                "num_processes": _first_set(NUM_PROCESSES_VARS, environ),
                "process_id": _first_set(PROCESS_ID_VARS, environ)}
    if any(explicit.values()):
        missing = [names[0] for names, found in zip((COORDINATOR_VARS, NUM_PROCESSES_VARS, PROCESS_ID_VARS),
                                                   explicit.values()) if found is None]
        if missing:
            given = ", ".join(f"{f[0]}={f[1]}" for f in explicit.values() if f)
            raise ValueError(f"distributed JAX half configured: {given} set but {', '.join(missing)} missing "
                             f"(set all three, or none for a single process)")
        count, index = _int_var(explicit["num_processes"]), _int_var(explicit["process_id"])
        if count < 1 or not 0 <= index < count:
            raise ValueError(f"distributed JAX: process id {index} is not in 0..{count - 1} "
                             f"({explicit['process_id'][0]}, {explicit['num_processes'][0]})")
        return {"method": "explicit", "coordinator_address": explicit["coordinator_address"][1],
                "num_processes": count, "process_id": index}
    request = environ.get(REQUEST_VAR, "")
    if request not in ("", "0", "1"):
        raise ValueError(f"environment variable {REQUEST_VAR}={request!r}: expected 0 or 1")
    if request == "1":
        return {"method": "requested"}
    if request == "0":
        return None
    if "SLURM_NTASKS" in environ and _int_var(("SLURM_NTASKS", environ["SLURM_NTASKS"])) > 1:
        missing = [v for v in SLURM_VARS if v not in environ]
        if missing:
            raise ValueError(f"SLURM_NTASKS={environ['SLURM_NTASKS']} but {', '.join(missing)} not set: run one "
                             f"task per host with srun, or set {REQUEST_VAR}=0 for independent tasks")
        return {"method": "slurm"}
    if OMPI_VARS[0] in environ and _int_var(("OMPI_COMM_WORLD_SIZE", environ.get("OMPI_COMM_WORLD_SIZE", "1"))) > 1:
        if "OMPI_COMM_WORLD_RANK" not in environ:
            raise ValueError("Open MPI launch without OMPI_COMM_WORLD_RANK: cannot tell this process's id")
        return {"method": "ompi"}
    return None


def maybe_initialize_distributed(environ=None) -> dict | None:
    """Call ``jax.distributed.initialize()`` when the environment says this process is one of
    several; call it before anything else touches JAX's devices.

    Triggers (first match wins):

    - explicit: ``JAX_COORDINATOR_ADDRESS`` (``host:port`` of process 0), ``JAX_NUM_PROCESSES``
      and ``JAX_PROCESS_ID`` (or ``COORDINATOR_ADDRESS``, ``NUM_PROCESSES``, ``PROCESS_ID``) —
      all three or none;
    - ``MCIA_DISTRIBUTED=1``: JAX's own cluster detection (Cloud TPU pod slices, whose
      ``TPU_*`` settings JAX reads from the TPU metadata, Kubernetes, ...);
      ``MCIA_DISTRIBUTED=0``: no detection (the launchers below are ignored);
    - SLURM with ``SLURM_NTASKS > 1`` (``srun``: one task per host), Open MPI with
      ``OMPI_COMM_WORLD_SIZE > 1`` (``mpirun``).

    A half-set configuration raises ValueError (see :func:`distributed_settings`) rather than
    running as a single process by mistake (JAX raises RuntimeError when its backend is already
    up: too late to start). ``MCIA_PEER_TIMEOUT`` (seconds, default 100): a peer silent that long
    counts as dead, and a process that stopped (finished, or an error) waits that long for the
    others at shutdown; either way the run then ends with JAX's error instead of hanging.
    Already initialised: nothing to do. -> the settings used (None when single-process).
    """
    environ = os.environ if environ is None else environ
    settings = distributed_settings(environ)
    if settings is None or jax.distributed.is_initialized():
        return settings
    timeout = _int_var((PEER_TIMEOUT_VAR, environ.get(PEER_TIMEOUT_VAR) or str(PEER_TIMEOUT_DEFAULT_S)))
    if timeout < 1:
        raise ValueError(f"environment variable {PEER_TIMEOUT_VAR}={timeout}: expected seconds >= 1")
    explicit = settings["method"] == "explicit"
    # JAX's shutdown default (300 s) would keep a process that failed alone waiting at the exit
    # barrier while the others wait in a collective for it.
    jax.distributed.initialize(settings["coordinator_address"] if explicit else None,
                               settings["num_processes"] if explicit else None,
                               settings["process_id"] if explicit else None, heartbeat_timeout_seconds=timeout,
                               shutdown_timeout_seconds=timeout)
    return settings


def devices_field():
    """The ``devices`` setting every command shares: how many of ``jax.devices()`` its batch is
    split over; 0 = all available."""
    return dataclasses.field(default=0)


def make_mesh(num_devices: int | None = None) -> Mesh:
    """A 1-D mesh (axis ``"batch"``) of the first ``num_devices`` of ``jax.devices()`` (all of
    them by default, every host's after :func:`maybe_initialize_distributed`)."""
    devices = jax.devices()
    n = len(devices) if num_devices is None else int(num_devices)
    if n < 1:
        raise ValueError(f"make_mesh: num_devices must be at least 1, got {num_devices}")
    if n > len(devices):
        raise ValueError(f"make_mesh: {n} devices asked for, only {len(devices)} available "
                         f"({devices[0].platform}); on CPU, force more with "
                         f"XLA_FLAGS=--xla_force_host_platform_device_count={n}")
    mesh = Mesh(np.array(devices[:n]), (BATCH,), axis_types=(AxisType.Auto,))
    _connect(mesh)
    return mesh


_connected: set[tuple[int, ...]] = set()  # device ids of the meshes whose collectives are connected


def _connect(mesh: Mesh) -> None:
    """Several processes: connect the mesh's cross-process collectives now, while every process
    is at the same line.

    On CPU the collectives go through gloo, whose communicator for a set of devices is made at
    the first collective over it and waits only 30 s (hard-coded) for the other processes to
    join. The first collective of a job comes after its first compile, and compile times differ
    between processes (one reads the compilation cache, the other compiles; a loaded machine):
    past 30 s the early process dies with "Gloo context initialization failed". So every process
    waits at a coordination-service barrier (:data:`MESH_BARRIER_S`), then runs one small sum over
    the mesh, which makes the communicator that the job's collectives over these devices reuse.
    One process, or a mesh within one process: nothing to do."""
    if jax.process_count() == 1 or len({d.process_index for d in mesh.devices.flat}) == 1:
        return
    from jax._src import distributed  # the coordination client: the only barrier that takes a timeout

    ids = tuple(int(d.id) for d in mesh.devices.flat)
    if ids in _connected:
        return  # every process made this mesh before, in the same order: connected then
    _connected.add(ids)
    distributed.global_state.client.wait_at_barrier(f"mcia_mesh_{'_'.join(map(str, ids))}", MESH_BARRIER_S * 1000)
    local = sum(d.process_index == jax.process_index() for d in mesh.devices.flat)
    if local == 0:
        return  # no device of this process in the mesh: not part of its communicator
    ones = jax.make_array_from_process_local_data(batch_sharding(mesh), np.ones((local,), np.float32))
    total = float(jax.jit(lambda x: x.sum(), out_shardings=replicated(mesh))(ones).addressable_data(0))
    if total != mesh.devices.size:
        raise RuntimeError(f"make_mesh: the sum over {mesh.devices.size} devices of ones gave {total}")


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading axis split over the mesh's ``"batch"`` axis, the rest whole on each device."""
    return NamedSharding(mesh, PartitionSpec(BATCH))


def replicated(mesh: Mesh) -> NamedSharding:
    """A whole copy on every device of the mesh."""
    return NamedSharding(mesh, PartitionSpec())


def mesh_size(mesh: Mesh | None) -> int:
    """Devices in ``mesh`` (1 for None)."""
    return 1 if mesh is None else int(mesh.devices.size)


def check_divisible(size: int, mesh: Mesh | None, what: str = "batch size") -> None:
    """ValueError unless ``size`` splits evenly over the mesh's devices."""
    n = mesh_size(mesh)
    if size % n:
        raise ValueError(f"{what} {size} is not divisible by the device count {n}: use a multiple of {n} "
                         f"or fewer devices")


def shard_batch(tree: Any, mesh: Mesh, axis: int = 0) -> Any:
    """Every leaf of ``tree`` placed with its ``axis`` (default the leading one, ``[B, ...]``)
    split over the mesh's devices: device ``d`` holds rows ``d * B / n .. (d + 1) * B / n``.

    ValueError naming the leaf's shape when a leaf's ``axis`` is not a multiple of the device
    count (or the leaf has no such axis). -> the same tree of sharded ``jax.Array``s.
    """
    n = mesh_size(mesh)

    def put(leaf):
        shape = np.shape(leaf)
        if len(shape) <= axis:
            raise ValueError(f"shard_batch: leaf of shape {shape} has no axis {axis} to shard")
        if shape[axis] % n:
            raise ValueError(f"shard_batch: axis {axis} of shape {shape} has size {shape[axis]}, not divisible "
                             f"by the device count {n}")
        spec = PartitionSpec(*([None] * axis + [BATCH]))
        return jax.device_put(leaf, NamedSharding(mesh, spec))

    return jax.tree_util.tree_map(put, tree)


def replicate(tree: Any, mesh: Mesh) -> Any:
    """Every leaf of ``tree`` copied whole to every device of the mesh (parameters, tables)."""
    return jax.device_put(tree, replicated(mesh))


def constrain_batch(tree: Any, mesh: Mesh | None) -> Any:
    """Inside ``jit`` (or eagerly): ask XLA to keep each leaf's leading axis split over the mesh
    (``with_sharding_constraint``); the values are unchanged.

    Leaves without a leading axis, or whose leading axis is not a multiple of the device count
    (a scene of 3 planning units on 4 devices), are constrained replicated instead: correct,
    just not split. A no-op when ``mesh`` is None or has one device, so single-device programs
    are exactly what they were.
    """
    n = mesh_size(mesh)
    if n == 1:
        return tree
    split, whole = batch_sharding(mesh), replicated(mesh)

    def constrain(leaf):
        shape = np.shape(leaf)
        sharding = split if len(shape) >= 1 and shape[0] % n == 0 else whole
        return jax.lax.with_sharding_constraint(leaf, sharding)

    return jax.tree_util.tree_map(constrain, tree)


def constrain_replicated(tree: Any, mesh: Mesh | None) -> Any:
    """Inside ``jit``: keep every leaf whole on every device (parameters, optimiser state); a
    no-op when ``mesh`` is None or has one device."""
    if mesh_size(mesh) == 1:
        return tree
    return jax.lax.with_sharding_constraint(tree, replicated(mesh))


def is_main_process() -> bool:
    """True in the process that writes files (process 0; the only one without jax.distributed)."""
    return jax.process_index() == 0


def to_host(tree: Any) -> Any:
    """Every leaf as a whole NumPy array on this host (for checkpoints and reports). With several
    processes, arrays split over other hosts' devices are gathered first: a collective, so every
    process must call it at the same point."""
    if jax.process_count() == 1:
        return jax.device_get(tree)
    from jax.experimental import multihost_utils

    return multihost_utils.process_allgather(tree, tiled=True)
