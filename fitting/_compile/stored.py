"""Serialised programs: the fit's jitted programs stored next to JAX's persistent compilation cache,
so that a later process loads them instead of tracing, lowering and compiling them again.

JAX's persistent cache skips XLA's compilation, but a process still traces and lowers every program
to find its cache key; for the CLI's default fit that was about half of a warm run
(docs/architecture.md, "Measured design choices"). ``serialised(fn)`` wraps a jitted function: once
``enable(folder)`` has been called (the CLI does, with its cache folder), a call with concrete
arrays looks up the program for its static arguments and its arguments' shapes and dtypes in
``folder``. It keeps two files per program, written atomically: the program exported with
``jax.export`` (``.jax``) and its compiled executable (``.xla``,
``jax.experimental.serialize_executable``). A later call loads the executable; where that fails
(another machine's CPU features, a damaged file) or there is none it compiles the exported program,
which needs no tracing, and stores the executable, unless JAX's persistent cache answered that
compile (``_compile_and_store``). Without ``enable``, under a transformation, with several devices
(the multi-start fits are then sharded), or with static arguments that have no stable ``repr`` (a
callable), it calls ``fn`` itself. The key holds the jax and jaxlib versions and a digest of the
package's own source files, so an edited package never runs a program stored by an older one.

Nothing stored can run code that this installation did not write. Each file is sealed with an
HMAC-SHA256 of its name and content under a key of this cache (``.key``, 32 random bytes, created
0600), and a file whose seal does not verify (damaged, foreign, or copied under another name) is
never loaded. No file is read with pickle: an executable is stored as the bytes of its
serialisation, and its argument and result structures come from the call and from the exported
program beside it. The folder is 0700 and its files 0600, whatever the umask. A stored program that
fails to load or to run is deleted and built again once, with a warning.
"""

from __future__ import annotations

import functools
import hashlib
import hmac
import os
import pathlib
import secrets
import stat
import warnings

import jax
import numpy as np
from jax._src.lib import lapack
from jax.experimental import serialize_executable
from jaxlib import version as jaxlib_version

import viscoimpact_jax as vi
from viscoimpact_jax._factored import SceneFactors
from viscoimpact_jax._io import atomic_path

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

_state = {"folder": None, "loaded": {}, "unwritable": set()}
_SOURCE_DIGEST = None


def enable(folder) -> None:
    """Store and load programs under ``folder``/programs (None: off)."""
    _state["folder"] = None if folder is None else os.path.join(folder, "programs")
    _state["loaded"] = {}
    _state["key"] = None


MAGIC = b"viscoimpact-sealed-1\n"


def private_folder(folder) -> None:
    """Create ``folder`` (and its parents) and make it 0700, whatever the umask."""
    os.makedirs(folder, mode=0o700, exist_ok=True)
    os.chmod(folder, 0o700)


def _cache_key(folder) -> bytes | None:
    """This cache's sealing key (``folder``/.key, 32 random bytes), created 0600 where missing; None
    where it cannot be made or is not private to this user (then nothing is loaded or stored)."""
    if _state.get("key") is not None:
        return _state["key"]
    path = os.path.join(folder, ".key")
    try:
        private_folder(folder)
        try:
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "wb") as f:
                f.write(secrets.token_bytes(32))
        except FileExistsError:
            pass
        st = os.lstat(path)
        if not stat.S_ISREG(st.st_mode) or st.st_mode & 0o077 or st.st_uid != os.getuid():
            raise OSError(f"{path} is not a private file of this user")
        _state["key"] = pathlib.Path(path).read_bytes()
    except OSError as e:
        _warn_once(
            folder,
            f"cannot store compiled programs in {folder}: no private key there ({e}); this run "
            "neither loads nor stores them (VISCOIMPACT_CACHE_DIR picks another folder)",
        )
        return None
    return _state["key"]


def _seal(key: bytes, name: str, blob: bytes) -> bytes:
    return MAGIC + hmac.new(key, name.encode() + b"\0" + blob, hashlib.sha256).digest() + blob


def _unseal(key: bytes, name: str, data: bytes) -> bytes | None:
    """The content of a sealed file, or None where its seal does not verify."""
    if not data.startswith(MAGIC) or len(data) < len(MAGIC) + 32:
        return None
    mac, blob = data[len(MAGIC) : len(MAGIC) + 32], data[len(MAGIC) + 32 :]
    good = hmac.new(key, name.encode() + b"\0" + blob, hashlib.sha256).digest()
    return blob if hmac.compare_digest(mac, good) else None


def _read_sealed(path) -> bytes | None:
    """The verified content of the sealed file at ``path``; None where it is missing or does not
    verify (then it is deleted, with a warning: it is built again)."""
    key = _cache_key(os.path.dirname(path))
    if key is None or not os.path.exists(path):
        return None
    try:
        blob = _unseal(key, os.path.basename(path), pathlib.Path(path).read_bytes())
    except OSError:
        return None
    if blob is None:
        _delete(path, "does not verify: damaged, or not written by this installation")
    return blob


def _delete(path, why) -> None:
    try:
        os.unlink(path)
    except OSError:
        pass
    warnings.warn(
        f"a stored program {os.path.basename(path)} {why}; it was deleted and is built again",
        ProgramStoreWarning,
        stacklevel=4,
    )


def _source_digest() -> str:
    global _SOURCE_DIGEST
    if _SOURCE_DIGEST is None:
        h = hashlib.sha256(f"{jax.__version__} {jaxlib_version.__version__}".encode())
        here = pathlib.Path(__file__).resolve().parent
        for pkg in (here, here.parent / "viscoimpact_jax"):
            for f in sorted(pkg.glob("*.py")):
                h.update(f.name.encode() + f.read_bytes())
        _SOURCE_DIGEST = h.hexdigest()
    return _SOURCE_DIGEST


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
            _source_digest(),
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


def serialised(jitted, static_argnames):
    """``jitted`` (a ``jax.jit`` function with these static argument names), run through a stored
    exported program when ``enable`` has named a folder (module docstring)."""
    static_names = frozenset(static_argnames)

    @functools.wraps(jitted)
    def call(*args, **kwargs):
        folder = _state["folder"]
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
        program = _state["loaded"].get(key) or _load_or_export(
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
    _state["loaded"].pop(key, None)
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
        _state["loaded"][key] = functools.partial(jitted, **static)
        return _state["loaded"][key]
    executables = jax.default_backend() == "cpu"  # where loading them was tested (_load_executable)
    exported = _load_exported(path + ".jax") if stored else None
    compiled = _load_executable(path + ".xla", exported, args, dynamic) if executables else None
    if compiled is not None:
        _state["loaded"][key] = compiled
        return compiled
    if exported is None:
        try:
            exported = jax.export.export(_jax_jit(jitted), disabled_checks=_UNGUARANTEED_CALLS)(
                *args, **static, **dynamic
            )
            blob = exported.serialize()
        except Exception:
            _state["loaded"][key] = functools.partial(jitted, **static)
            return _state["loaded"][key]
        _store(path + ".jax", blob)
    program = jax.jit(
        _named_for_this_version(exported.call),
        compiler_options=getattr(jitted, "compiler_options", lambda: None)(),
    )
    _state["loaded"][key] = (
        _compile_and_store(program, args, dynamic, path + ".xla") if executables else program
    )
    return _state["loaded"][key]


def _named_for_this_version(call):
    """``call`` under a name that holds the package's source digest: the name of the program it
    compiles to, which enters JAX's persistent cache key, so that a new version of the package
    compiles its stored programs afresh instead of loading the old version's from that cache
    (``_compile_and_store``)."""

    def stored(*args, **kwargs):
        return call(*args, **kwargs)

    stored.__name__ = stored.__qualname__ = f"stored_{_source_digest()[:16]}"
    return stored


def _load_exported(path):
    """The exported program stored (sealed) at ``path``, or None where there is none or it does not
    verify or deserialise (deleted then: it is exported again)."""
    blob = _read_sealed(path)
    if blob is None:
        return None
    try:
        return jax.export.deserialize(bytearray(blob))
    except Exception as e:
        _delete(path, f"does not deserialise ({type(e).__name__})")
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
    loading it
    skips the lowering and the compilation cache's lookup (docs/architecture.md, "Measured design
    choices"). A backend that cannot serialise its executables stores nothing, and neither does a
    compile that JAX's persistent cache answered: on XLA:CPU (jaxlib 0.10.2) such an executable
    serialises without its kernels, and the process that loads it fails when it runs it ("Function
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


class ProgramStoreWarning(UserWarning):
    """The folder for stored programs cannot be written: the run goes on without storing them."""


def _store(path, blob: bytes) -> None:
    """Write ``blob`` sealed (``_seal``) to ``path`` atomically, 0600, creating its folder 0700. A
    folder that cannot be written (a read-only or full disk, a path through a file) only costs the
    next run its stored
    programs: one warning per folder, and the run goes on."""
    folder = os.path.dirname(path)
    key = _cache_key(folder)
    if key is None:
        return
    try:
        private_folder(folder)
        with atomic_path(path, mode=0o600) as tmp:
            pathlib.Path(tmp).write_bytes(_seal(key, os.path.basename(path), blob))
    except OSError as e:
        _warn_once(
            folder,
            f"cannot store compiled programs in {folder} ({e}); this run goes on without storing "
            "them (VISCOIMPACT_CACHE_DIR picks another folder)",
        )


def _warn_once(folder, text) -> None:
    if folder not in _state["unwritable"]:
        _state["unwritable"].add(folder)
        warnings.warn(text, ProgramStoreWarning, stacklevel=3)
