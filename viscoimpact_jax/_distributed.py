"""Several processes (``jax.distributed``): the global mesh, global arrays built from host data, and
results brought back to the host. One process with its local devices takes the plain ``device_put``
/ ``device_get`` path, so single-process behaviour does not depend on this module's multi-process
branches.

Conventions (docs/batches.md, "Several processes"): the mesh lists the devices process by process,
    so that each
process's devices hold one contiguous block of a sharded axis; "full" inputs are the same host array
in every process (each process materializes only its own devices' shards); "process-local" inputs
are each process's own rows, concatenated in process order.
"""

from __future__ import annotations

import jax
import numpy as np
from jax._src import clusters
from jax._src import distributed as jd
from jax._src.lib import _jax
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

AXIS = "scenes"


def global_mesh(devices=None) -> Mesh:
    """A 1-D mesh over ``devices`` (default: every device of every process), ordered by (process,
    id)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(sorted(devices, key=lambda d: (d.process_index, d.id))), (AXIS,))


def spans_processes(mesh: Mesh) -> bool:
    """Whether the mesh has devices of another process (then results need a gather)."""
    return any(d.process_index != jax.process_index() for d in mesh.devices.flat)


def process_count(mesh: Mesh) -> int:
    """How many processes own devices of the mesh."""
    return len({d.process_index for d in mesh.devices.flat})


def local_device_count(mesh: Mesh) -> int:
    """This process's devices in the mesh."""
    return sum(d.process_index == jax.process_index() for d in mesh.devices.flat)


def sharded(mesh: Mesh) -> NamedSharding:
    """Leading axis split over the mesh."""
    return NamedSharding(mesh, PartitionSpec(AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, PartitionSpec())


def put_full(array, sharding: NamedSharding):
    """A global array from a host array that every process holds in full: each process builds only
    the shards of its own devices (``jax.make_array_from_callback``)."""
    array = np.asarray(array)
    if not spans_processes(sharding.mesh):
        return jax.device_put(array, sharding)
    return jax.make_array_from_callback(array.shape, sharding, lambda index: array[index])


def put_full_tree(tree, sharding: NamedSharding):
    """``put_full`` of every leaf of a pytree (host or device arrays, the same in every process); in
    one process, one ``jax.device_put`` of the whole tree, which costs about half as much as one per
    leaf for many leaves."""
    if not spans_processes(sharding.mesh):
        return jax.device_put(jax.tree_util.tree_map(np.asarray, tree), sharding)
    return jax.tree_util.tree_map(lambda v: put_full(v, sharding), tree)


def put_local(array, mesh: Mesh):
    """A global array, sharded along axis 0, from this process's rows (each process passes the same
    number of rows, a multiple of its device count): ``jax.make_array_from_process_local_data``."""
    array = np.asarray(array)
    if not spans_processes(mesh):
        return jax.device_put(array, sharded(mesh))
    shape = (array.shape[0] * process_count(mesh),) + array.shape[1:]
    return jax.make_array_from_process_local_data(sharded(mesh), array, shape)


def fetch_full(tree):
    """Host numpy copies of global arrays, whole in every process (``process_allgather`` across
    processes)."""
    leaves = jax.tree_util.tree_leaves(tree)
    if all(getattr(v, "is_fully_addressable", True) for v in leaves):
        return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))
    return jax.tree_util.tree_map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))


def fetch_local(tree, mesh: Mesh):
    """This process's rows of global arrays sharded along axis 0 (the inverse of ``put_local``)."""
    if not spans_processes(mesh):
        return jax.tree_util.tree_map(np.asarray, jax.device_get(tree))
    local = multihost_utils.global_array_to_host_local_array(tree, mesh, PartitionSpec(AXIS))
    return jax.tree_util.tree_map(np.asarray, local)


def gather_rows(columns: dict) -> dict:
    """Every process's rows of host arrays (1-D, any length per process), concatenated in process
    order, in every process. One process: the arrays themselves."""
    if jax.process_count() == 1:
        return columns
    n = int(next(iter(columns.values())).shape[0])
    counts = _every_process(n)
    width = max(int(counts.max()), 1)
    padded = {k: np.concatenate([v, np.zeros(width - n, v.dtype)]) for k, v in columns.items()}
    stacked = multihost_utils.process_allgather(padded)  # (processes, width) each
    return {
        k: np.concatenate([np.asarray(v)[p, : counts[p]] for p in range(counts.size)])
        for k, v in stacked.items()
    }


def max_over_processes(value: int) -> int:
    """The largest of an integer across processes (every process calls it)."""
    if jax.process_count() == 1:
        return int(value)
    return int(_every_process(value).max())


def _every_process(value: int) -> np.ndarray:
    """Each process's value of an integer, in process order (every process calls it)."""
    return np.asarray(multihost_utils.process_allgather(np.asarray([value], np.int64))).reshape(-1)


def initialize(
    coordinator: str | None = None,
    num_processes: int | None = None,
    process_id: int | None = None,
    *,
    heartbeat_timeout_s: int = 100,
    on_lost=None,
) -> None:
    """``jax.distributed.initialize`` for the CLI: with all three arguments on one machine or a
    fixed cluster; with none on a cluster JAX detects (SLURM's SLURM_* variables, Open MPI, ...). A
    peer that does not join within ``heartbeat_timeout_s`` seconds, or that stops sending heartbeats
    for as long, calls ``on_lost(message)`` (which should end the process) instead of XLA's default,
    which aborts the process (SIGABRT, exit 134) from its heartbeat thread. Built as JAX's own
    initialize (jax/_src/distributed.py, jax 0.10), whose public entry point takes no such
    callback."""
    if None in (coordinator, num_processes, process_id):
        coordinator, num_processes, process_id, _ = (
            clusters.ClusterEnv.auto_detect_unset_distributed_params(
                coordinator, num_processes, process_id, None, None, heartbeat_timeout_s
            )
        )
    state = jd.global_state
    if state.client is not None:
        raise RuntimeError("distributed.initialize should only be called once")
    state.coordinator_address, state.process_id, state.num_processes = (
        coordinator,
        process_id,
        num_processes,
    )
    if process_id == 0:
        state.service = _jax.get_distributed_runtime_service(
            "[::]:" + coordinator.rsplit(":", 1)[1],
            num_processes,
            heartbeat_timeout=heartbeat_timeout_s,
            shutdown_timeout=heartbeat_timeout_s,
        )

    def missed(*status):
        text = " ".join(str(s) for s in status).splitlines()[0][:300] if status else "no heartbeat"
        if on_lost is not None:
            on_lost(f"lost contact with the coordination service or a peer ({text})")

    state.client = _jax.get_distributed_runtime_client(
        coordinator,
        process_id,
        init_timeout=heartbeat_timeout_s,
        shutdown_timeout=heartbeat_timeout_s,
        heartbeat_timeout=heartbeat_timeout_s,
        missed_heartbeat_callback=missed,
        shutdown_on_destruction=False,
        use_compression=True,
    )
    state.client.connect()
    state.initialize_preemption_sync_manager()
