"""Large batches: chunked (bounded memory) and sharded over the available devices (jax.sharding)."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from . import _distributed, _domain
from ._material import MATERIAL_FIELDS, Material
from ._method.closed_form import ClosedForm
from ._rate import constant_material_only
from ._scene import SCENE_FIELDS, Scene
from ._sensitivity import check_outputs, needs_tangential

# scenes per chunk: about 100 MB of float64 intermediates for the full model
DEFAULT_CHUNK = 1 << 17
# Scenes per cache block inside a chunk. XLA:CPU writes each of the closed form's ~30 fused
# intermediates to memory; at 2^16 scenes (512 KiB per float64 array) they stay in L2 and the full
# model runs about 1.5x faster than on one flat 10^6 batch (benchmarks/bench_forward.py).
DEFAULT_BLOCK = 1 << 16


@functools.partial(jax.jit, static_argnames=("outputs", "method", "tangential", "n_dev", "block"))
def _kernel(material, scene, *, outputs, method, tangential, n_dev=1, block=None):
    """The requested outputs of one chunk. Fields are scalars or 1-D of the chunk's length; with
    ``block``, each device's share is evaluated ``block`` scenes at a time (a vmap of the one-scene
    model) in a ``fori_loop`` (cache blocking)."""

    def run(mat, sc):
        r = method.simulate(mat, sc, tangential)
        return _domain.finite_outputs({o: getattr(r, o) for o in outputs}, r.valid, r.status)

    leaves = jax.tree_util.tree_leaves((material, scene))
    size = max(int(np.prod(v.shape)) for v in leaves)
    per_dev = size // n_dev
    if block is None or per_dev <= block or per_dev % block or size % n_dev:
        return run(material, scene)

    # (size,) -> (n_dev, per_dev): each device keeps its contiguous share; the loop runs along axis
    # 1.
    def split(v):
        return v if v.ndim == 0 else v.reshape(n_dev, per_dev)

    mat, sc = jax.tree_util.tree_map(split, (material, scene))

    def take(i):
        return lambda v: (
            v if v.ndim == 0 else jax.lax.dynamic_slice_in_dim(v, i * block, block, axis=1)
        )

    shapes = jax.eval_shape(run, *jax.tree_util.tree_map(take(0), (mat, sc)))
    init = {k: jnp.zeros((n_dev, per_dev), v.dtype) for k, v in shapes.items()}

    # each block: jax.vmap of the one-scene model over the devices' rows and the block's scenes
    axes = jax.tree_util.tree_map(lambda v: None if v.ndim == 0 else 0, (mat, sc))
    run_block = jax.vmap(jax.vmap(run, in_axes=axes), in_axes=axes)

    def body(i, acc):
        out = run_block(*jax.tree_util.tree_map(take(i), (mat, sc)))
        return {
            k: jax.lax.dynamic_update_slice_in_dim(
                acc[k], jnp.broadcast_to(out[k], (n_dev, block)), i * block, axis=1
            )
            for k in acc
        }

    acc = jax.lax.fori_loop(0, per_dev // block, body, init)
    return {k: v.reshape(size) for k, v in acc.items()}


def _chunking(n, n_dev, chunk_size, block_size, blocked: bool):
    """(chunk, block): scenes per chunk, at most n and a multiple of the device count (and of n_dev
    * block), and scenes per cache block, or None when not ``blocked``. Blocking pays off for the
      closed form's tangential part (~30 intermediates); the normal part alone fuses into a few
      loops that XLA already runs on all cores, and blocking made it 2-3x slower."""
    chunk = int(chunk_size or DEFAULT_CHUNK)
    if chunk <= 0:
        raise ValueError(f"chunk_size must be > 0, got {chunk_size}")
    if block_size is not None and int(block_size) <= 0:
        raise ValueError(f"block_size must be > 0 or None, got {block_size}")
    chunk = -(-min(chunk, max(n, 1)) // n_dev) * n_dev
    block = int(block_size) if block_size is not None and blocked else None
    if block is not None and chunk > n_dev * block:
        chunk = -(-chunk // (n_dev * block)) * (n_dev * block)
    return chunk, block


def simulate_batch(
    material: Material,
    scenes: Scene,
    outputs=("restitution", "contact_time", "v_tangential_exit"),
    method=None,
    chunk_size: int | None = None,
    *,
    block_size: int | None = DEFAULT_BLOCK,
    dtype=None,
    devices=None,
    progress=None,
    process_local: bool = False,
) -> dict:
    """Simulate N scenes in fixed-size chunks, each sharded across devices over a 1-D mesh.

    Args:
        material: one Material (scalar fields), or fields of length N (chunked with the scenes).
        scenes: Scene whose fields are scalars or length-N arrays (host numpy arrays are fine) [SI
            units].
        outputs: Rebound fields to return (static: only these are computed; the tangential model is
            not traced unless a tangential output is asked for and some scene has v_tangential or
            spin).
        method: ClosedForm() (default) or Numerical(...).
        chunk_size: scenes per chunk (default 131072), rounded up to a multiple of the device count
            (and of ``block_size`` per device). Peak memory is about N x (inputs + outputs) plus one
            chunk's intermediates.
        block_size: scenes per cache block within a device's share of a chunk (default 65536; None:
            none). Used by the closed form when it computes the tangential model.
        dtype: float dtype of the computation (default: float64 if x64 is on, else float32).
        devices: devices of the mesh (default: jax.devices(), all devices of all processes).
        progress: optional callable(done, total) after each chunk (``process_local``: this process's
            rows).
        process_local: several processes only. False (the default): every process passes the same
            full-size inputs and gets every result. True: each process passes its own scenes (any
            number, scalar fields equal in every process) and gets the results of its own rows; the
            global batch is the processes' rows in process order.

    Returns: dict output -> numpy array (N,), plus "valid" (bool) and "status" (int32).

    Several processes (after ``jax.distributed.initialize()``): each chunk is split over the devices
    of all processes; each process builds only its own devices' shards, and with
    ``process_local=False`` the results are gathered back to every process (``process_allgather``).
    docs/batches.md gives the launch.
    """
    constant_material_only(material, "simulate_batch")
    outputs = check_outputs(outputs)
    method = ClosedForm() if method is None else method
    dtype = np.dtype(dtype or (jnp.float64 if jax.config.jax_enable_x64 else jnp.float32))
    leaves = _leaves(material, scenes, keep_length_one=process_local)
    n = int(np.prod(np.broadcast_shapes(*(v.shape for v in leaves.values()))))
    tangential = needs_tangential(outputs, scenes)
    mesh = _distributed.global_mesh(devices)
    local = process_local and _distributed.spans_processes(mesh)
    chunk, block, n_chunks = _plan(
        n, mesh, chunk_size, block_size, tangential and method.cache_blocked, local
    )
    replicated, rows = _distributed.replicated(mesh), _distributed.sharded(mesh)
    per_scene = {f for f, v in leaves.items() if v.ndim == 1}
    const = {
        f: jax.device_put(jnp.asarray(v, dtype), replicated)
        for f, v in leaves.items()
        if f not in per_scene
    }

    def launch(i):
        start = i * chunk
        stop = min(start + chunk, n)
        args = dict(const)
        for f in per_scene:
            part = _padded(leaves[f][start:stop], chunk, dtype)
            args[f] = (
                _distributed.put_local(part, mesh) if local else _distributed.put_full(part, rows)
            )
        mat = Material(*(args.get(f) for f in MATERIAL_FIELDS))  # friction None: no slip
        sc = Scene(*(args[f] for f in SCENE_FIELDS))
        out = _kernel(
            mat,
            sc,
            outputs=outputs,
            method=method,
            tangential=tangential,
            n_dev=mesh.devices.size,
            block=block,
        )
        return start, stop, out

    def fetch(out):
        return _distributed.fetch_local(out, mesh) if local else _distributed.fetch_full(out)

    return _run_chunks(launch, fetch, n, n_chunks, outputs, dtype, progress)


def _plan(n, mesh, chunk_size, block_size, blocked: bool, local: bool):
    """(chunk, block, number of chunks). ``local`` (process-local rows over several processes): the
    chunk is each process's share of a global chunk, sized by the largest process's row count so
    that every process makes the same number of collective calls."""
    if not local:
        chunk, block = _chunking(n, mesh.devices.size, chunk_size, block_size, blocked=blocked)
        return chunk, block, -(-n // chunk)
    n_max = _distributed.max_over_processes(n)
    per_process = -(-int(chunk_size or DEFAULT_CHUNK) // _distributed.process_count(mesh))
    chunk, block = _chunking(
        n_max, _distributed.local_device_count(mesh), per_process, block_size, blocked=blocked
    )
    return chunk, block, -(-n_max // chunk)


def _run_chunks(launch, fetch, n, n_chunks, outputs, dtype, progress) -> dict:
    """Launch chunk i + 1 before copying chunk i out (dispatch is asynchronous: the copy overlaps
    the next chunk's computation); the host arrays of every output, "valid" and "status"."""
    results = {o: np.empty(n, dtype) for o in outputs}
    results["valid"], results["status"] = np.empty(n, bool), np.empty(n, np.int32)

    def collect(start, stop, out):
        for k, v in fetch(out).items():
            if stop > start:
                results[k][start:stop] = v[: stop - start] if np.ndim(v) else v
        if progress is not None:
            progress(stop, n)  # a process past its last row (process_local) reports n

    pending = None
    for i in range(n_chunks):
        nxt = launch(i)
        if pending is not None:
            collect(*pending)
        pending = nxt
    if pending is not None:
        collect(*pending)
    return results


def _leaves(material, scenes, keep_length_one: bool = False) -> dict:
    """Host arrays of every Material and Scene field, scalar or 1-D. A length-1 field broadcasts
    like a scalar, except with ``keep_length_one`` (process-local rows: a process with one row must
    build the same program as the others)."""
    leaves = {
        f: np.asarray(getattr(material, f))
        for f in MATERIAL_FIELDS
        if getattr(material, f) is not None
    }
    leaves.update({f: np.asarray(getattr(scenes, f)) for f in SCENE_FIELDS})
    if not keep_length_one:
        leaves = {f: v.reshape(()) if v.shape == (1,) else v for f, v in leaves.items()}
    for f, v in leaves.items():
        if v.ndim > 1:
            raise ValueError(f"simulate_batch takes scalar or 1-D fields; {f} has shape {v.shape}")
    return leaves


def _padded(part, size: int, dtype):
    """``part`` cast and padded to ``size`` with its last scene (one compiled shape for every
    chunk); a process with no rows left pads with ones (any finite scene: the padding's results are
    discarded)."""
    part = part.astype(dtype, copy=False)
    if part.size == size:
        return part
    fill = part[-1] if part.size else np.ones((), dtype)
    return np.concatenate([part, np.full(size - part.size, fill, dtype)])
