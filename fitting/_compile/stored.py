"""Serialized programs: the fit's jitted programs stored next to JAX's persistent compilation cache,
so that a later process loads them instead of tracing, lowering and compiling them again.

JAX's persistent cache skips XLA's compilation, but a process still traces and lowers every program
to find its cache key; for the CLI's default fit that was about half of a warm run
(docs/devdocs/design-log.md). ``serialized(fn)`` wraps a jitted function: once ``enable(folder)``
has been called (the CLI does, with its cache folder), a call with concrete arrays looks up the
program for its static arguments and its arguments' shapes and dtypes in ``folder``. It keeps two
files per program, written atomically: the program exported with ``jax.export`` (``.jax``) and its
compiled executable (``.xla``, ``jax.experimental.serialize_executable``). A later call loads the
executable; where that fails (another machine's CPU features, a damaged file) or there is none it
compiles the exported program, which needs no tracing, and stores the executable, unless JAX's
persistent cache answered that compile (``_compile_and_store``). Without ``enable``, under a
transformation, with several devices (the multi-start fits are then sharded), or with static
arguments that have no stable ``repr`` (a callable), it calls ``fn`` itself. The key holds the jax
and jaxlib versions and a digest of the package's own source files, so an edited package never runs
a program stored by an older one.

Nothing stored can run code that this installation did not write. Each file is sealed with an
HMAC-SHA256 of its name and content under a key of this cache (``.key``, 32 random bytes, created
0600), and a file whose seal does not verify (damaged, foreign, or copied under another name) is
never loaded. No file is read with pickle: an executable is stored as the bytes of its
serialization, and its argument and result structures come from the call and from the exported
program beside it. The folder is 0700 and its files 0600, whatever the umask. A stored program that
fails to load or to run is deleted and built again once, with a warning.
"""

from __future__ import annotations

import functools
import hashlib
import os
import warnings

import jax
import numpy as np
from jax._src.lib import lapack
from jax.experimental import serialize_executable

import viscoimpact_jax as vi
from viscoimpact_jax._factored import SceneFactors

from .cache import CACHE
from .sealed import ProgramStoreWarning as ProgramStoreWarning
from .sealed import _cache_key, _delete, _read_sealed, _store

# the pytrees in the programs' arguments and results besides dicts and tuples
# (fitting._solver.solvers: Solution)
jax.export.register_namedtuple_serialization(
    SceneFactors, serialized_name="viscoimpact.SceneFactors"
)


def _no_auxdata(aux) -> bytes:
    # a dataclass pytree with static fields: export fails, and the program runs plainly
    if aux != ():
        raise ValueError(f"unexpected pytree auxdata {aux!r}")
    return b""


for _cls in (vi.Material, vi.Scene):  # jax.tree_util.register_dataclass nodes without static fields
    jax.export.register_pytree_node_serialization(
        _cls,
        serialized_name=f"viscoimpact.{_cls.__name__}",
        serialize_auxdata=_no_auxdata,
        deserialize_auxdata=lambda _: (),
    )

# LAPACK kernels that jax.export does not guarantee across jax versions (lineax's QR, in
# fitting.Optimistix's solves, applies Q with ormqr): safe here, as a stored program is keyed to the
# jax version that stored it
_UNGUARANTEED_CALLS = tuple(
    jax.export.DisabledSafetyCheck.custom_call(f"lapack_{t}ormqr_ffi") for t in "sdcz"
)


def enable(folder) -> None:
    """Store and load programs under ``folder``/programs (None: off)."""
    CACHE.enable(folder)


def _aval(x) -> str:
    a = np.asarray(x) if not hasattr(x, "dtype") else x
    # a Python scalar is weakly typed: a stored executable takes only the types it was compiled for
    weak = isinstance(x, (bool, int, float, complex)) or getattr(
        getattr(x, "aval", None), "weak_type", False
    )
    return f"{a.dtype}{tuple(np.shape(a))}{weak}"


def _key(name, args, dynamic, static):
    leaves, tree = jax.tree_util.tree_flatten((args, dynamic))
    text = "|".join(
        [
            CACHE.source_digest(),
            name,
            jax.default_backend(),
            str(jax.config.jax_enable_x64),
            repr(sorted(static.items())),
            str(tree),
            ",".join(_aval(x) for x in leaves),
        ]
    )
    return hashlib.sha256(text.encode()).hexdigest()[:32]


def _stable(static) -> bool:
    return all(not callable(v) and " at 0x" not in repr(v) for v in static.values())


def _concrete(leaves) -> bool:
    return not any(isinstance(x, jax.core.Tracer) for x in leaves)


def serialized(jitted, static_argnames):
    """``jitted`` (a ``jax.jit`` function with these static argument names), run through a stored
    exported program when ``enable`` has named a folder (module docstring)."""
    static_names = frozenset(static_argnames)

    @functools.wraps(jitted)
    def call(*args, **kwargs):
        folder = CACHE.folder
        static = {k: v for k, v in kwargs.items() if k in static_names}
        dynamic = {k: v for k, v in kwargs.items() if k not in static_names}
        if (
            folder is None
            or jax.device_count() > 1
            or not _stable(static)
            or not _concrete(jax.tree_util.tree_leaves((args, dynamic)))
        ):
            return jitted(*args, **kwargs)
        key = _key(f"{jitted.__module__}.{jitted.__qualname__}", args, dynamic, static)
        program = CACHE.loaded.get(key) or _load_or_export(
            folder, key, jitted, args, static, dynamic
        )
        try:
            return program(*args, **dynamic)
        except Exception as e:  # a stored program that does not run: built again, once
            _discard(folder, key, e)
            return _load_or_export(folder, key, jitted, args, static, dynamic, stored=False)(
                *args, **dynamic
            )

    return call


def _discard(folder, key, error) -> None:
    """Delete the stored files of program ``key`` after it failed, with a warning."""
    CACHE.loaded.pop(key, None)
    for ext in (".jax", ".xla"):
        try:
            os.unlink(os.path.join(folder, key + ext))
        except OSError:
            pass
    warnings.warn(
        f"a stored program ({key}) failed to run ({type(error).__name__}: {str(error)[:200]}); it "
        "was "
        "deleted and is built again",
        ProgramStoreWarning,
        stacklevel=3,
    )


def _jax_jit(jitted):
    """The ``jax.jit`` object behind ``jitted`` (a ``fitting._compile.quick.QuickCompileJit`` holds
    one)."""
    return jitted.jitted() if hasattr(jitted, "jitted") else jitted


def _load_or_export(folder, key, jitted, args, static, dynamic, stored=True):
    """The program for ``key``: its stored executable where one loads (``_load_executable``); else
    the stored exported program (exported to ``folder`` first where missing, or where ``stored`` is
    False), compiled and its executable stored; else ``jitted`` itself (with the static arguments
    bound) where jax.export cannot store it (an effect, an unregistered pytree) or the folder has no
    usable key."""
    path = os.path.join(folder, key)
    if _cache_key(folder) is None:
        CACHE.loaded[key] = functools.partial(jitted, **static)
        return CACHE.loaded[key]
    executables = jax.default_backend() == "cpu"  # where loading them was tested (_load_executable)
    exported = _load_exported(path + ".jax") if stored else None
    compiled = _load_executable(path + ".xla", exported, args, dynamic) if executables else None
    if compiled is not None:
        CACHE.loaded[key] = compiled
        return compiled
    if exported is None:
        try:
            exported = jax.export.export(_jax_jit(jitted), disabled_checks=_UNGUARANTEED_CALLS)(
                *args, **static, **dynamic
            )
            blob = exported.serialize()
        except Exception:
            CACHE.loaded[key] = functools.partial(jitted, **static)
            return CACHE.loaded[key]
        _store(path + ".jax", blob)
    program = jax.jit(
        _named_for_this_version(exported.call),
        compiler_options=getattr(jitted, "compiler_options", lambda: None)(),
    )
    CACHE.loaded[key] = (
        _compile_and_store(program, args, dynamic, path + ".xla") if executables else program
    )
    return CACHE.loaded[key]


def _named_for_this_version(call):
    """``call`` under a name that holds the package's source digest: the name of the program it
    compiles to, which enters JAX's persistent cache key, so that a new version of the package
    compiles its stored programs afresh instead of loading the old version's from that cache
    (``_compile_and_store``)."""

    def stored(*args, **kwargs):
        return call(*args, **kwargs)

    stored.__name__ = stored.__qualname__ = f"stored_{CACHE.source_digest()[:16]}"
    return stored


def _load_exported(path):
    """The exported program stored (sealed) at ``path``, or None where there is none or it does not
    verify or deserialize (deleted then: it is exported again)."""
    blob = _read_sealed(path)
    if blob is None:
        return None
    try:
        return jax.export.deserialize(bytearray(blob))
    except Exception as e:
        _delete(path, f"does not deserialize ({type(e).__name__})")
        return None


def _load_executable(path, exported, args, dynamic):
    """The compiled executable stored (sealed) at ``path`` (``_compile_and_store``), for arguments
    of the structure of (args, dynamic) and results of ``exported``'s, or None where there is none,
    no exported program beside it, or it does not load: a damaged file, another jaxlib, or an
    XLA:CPU executable for CPU features this machine lacks (XLA's loader refuses it)."""
    if exported is None or not _lapack_ready():
        return None
    payload = _read_sealed(path)
    if payload is None:
        return None
    try:
        in_tree = jax.tree_util.tree_structure((tuple(args), dict(dynamic)))
        return serialize_executable.deserialize_and_load(payload, in_tree, exported.out_tree)
    except Exception as e:  # another jaxlib, or CPU features this machine lacks
        _delete(path, f"does not load ({type(e).__name__})")
        return None


def _lapack_ready() -> bool:
    """Whether jaxlib's LAPACK kernels are set up for a loaded executable. jaxlib takes LAPACK's
    function pointers (from scipy) when it lowers a linear-algebra operation; an executable loaded
    without any lowering in the process would call null pointers: the multi-start solve's eigh
    crashed with a segmentation fault."""
    try:
        lapack._lapack.initialize()
        return True
    except Exception:  # another jaxlib: no stored executables, the exported programs still serve
        return False


_CACHE_HIT = "/jax/compilation_cache/cache_hits"


def _compile_and_store(program, args, dynamic, path):
    """``program`` compiled for these arguments, its executable stored at ``path`` (atomically):
    loading it skips the lowering and the compilation cache's lookup (docs/devdocs/design-log.md). A
    backend that cannot serialize its executables stores nothing, and neither does a compile that
    JAX's persistent cache answered: on XLA:CPU (jaxlib 0.10.2) such an executable serializes
    without its kernels, and the process that loads it fails when it runs it ("Function
    add_divide_fusion not found"). Each version's programs compile under a name of their own
    (``_named_for_this_version``), so that cache answers only a version's own program again, where
    its stored executable did not load (a damaged file); a later run then compiles the exported
    program again, as this one did."""
    hits = []

    def listen(event, **_):
        if event == _CACHE_HIT:
            hits.append(event)

    jax.monitoring.register_event_listener(listen)
    try:
        compiled = program.lower(*args, **dynamic).compile()
    finally:
        jax.monitoring.unregister_event_listener(listen)
    if hits:
        return compiled
    try:
        payload, in_tree, _ = serialize_executable.serialize(compiled)
    except Exception:
        return compiled
    if in_tree != jax.tree_util.tree_structure((tuple(args), dict(dynamic))):
        return compiled  # a structure _load_executable would not rebuild: nothing stored
    _store(path, payload)
    return compiled
