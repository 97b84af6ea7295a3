"""Sealed files: each stored program is written with an HMAC-SHA256 of its name and content under
this cache's private key, atomically and 0600, and read back only where its seal verifies."""

from __future__ import annotations

import hashlib
import hmac
import os
import pathlib
import secrets
import stat
import warnings

from viscoimpact_jax._io import atomic_path

from .cache import CACHE

MAGIC = b"viscoimpact-sealed-1\n"


def private_folder(folder) -> None:
    """Create ``folder`` (and its parents) and make it 0700, whatever the umask."""
    os.makedirs(folder, mode=0o700, exist_ok=True)
    os.chmod(folder, 0o700)


def _cache_key(folder) -> bytes | None:
    """This cache's sealing key (``folder``/.key, 32 random bytes), created 0600 where missing; None
    where it cannot be made or is not private to this user (then nothing is loaded or stored)."""
    if CACHE.key is not None:
        return CACHE.key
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
        CACHE.key = pathlib.Path(path).read_bytes()
    except OSError as e:
        _warn_once(
            folder,
            f"cannot store compiled programs in {folder}: no private key there ({e}); this run "
            "neither loads nor stores them (VISCOIMPACT_CACHE_DIR picks another folder)",
        )
        return None
    return CACHE.key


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
    if folder not in CACHE.unwritable:
        CACHE.unwritable.add(folder)
        warnings.warn(text, ProgramStoreWarning, stacklevel=3)
