"""Atomic output files: write to a temporary file beside the target, then rename."""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path, mode=None):
    """Yield a temporary path in the target's folder; on success it is flushed to disk (fsync) and
    replaces ``path`` atomically, and the folder's entry is synced too. The file gets the
    permissions a plain ``open`` would give it (0o666 less the umask), not mkstemp's 0o600, unless
    ``mode`` names them."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    base, ext = os.path.splitext(os.path.basename(path))
    fd, tmp = tempfile.mkstemp(prefix=f".{base}.", suffix=f".tmp{ext}", dir=folder)
    os.fchmod(fd, (0o666 & ~_umask()) if mode is None else mode)
    os.close(fd)
    try:
        yield tmp
        _fsync_path(tmp)
        os.replace(tmp, path)
        _fsync_folder(folder)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def _fsync_path(path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_folder(folder) -> None:
    """Sync a folder's entries (the rename of a replaced file); a file system that cannot is left as
    it is."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_file(path, encoding="utf-8"):
    """Yield a text file open for writing that replaces ``path`` atomically when the block ends
    without error.

    On Linux the data go to an unnamed file (O_TMPFILE) that is linked into place only at the end: a
    process killed before then, even by SIGKILL or an abort, leaves nothing behind. Elsewhere (or on
    a file system without O_TMPFILE) it falls back to ``atomic_path``'s named temporary file,
    removed on any exception."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    try:
        # umask applies, as for open()
        fd = os.open(folder, getattr(os, "O_TMPFILE") | os.O_WRONLY, 0o666)
    except (AttributeError, OSError):
        with atomic_path(path) as tmp, open(tmp, "w", encoding=encoding, newline="") as f:
            yield f
        return
    with open(fd, "w", encoding=encoding, newline="") as f:
        yield f
        f.flush()
        os.fsync(fd)
        name = os.path.join(folder, f".{os.path.basename(path)}.{os.getpid()}.{id(f):x}.tmp")
        _link_unnamed(fd, name)
        try:
            os.replace(name, path)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(name)
            raise
        _fsync_folder(folder)


def _link_unnamed(fd: int, name: str) -> None:
    """Give the O_TMPFILE file ``fd`` a name: linkat(AT_SYMLINK_FOLLOW) on its /proc/self/fd entry
    (a dir_fd makes Python call linkat with that flag instead of link, which would not follow the
    /proc link)."""
    root = os.open("/", os.O_RDONLY)
    try:
        os.link(f"/proc/self/fd/{fd}", name, src_dir_fd=root, follow_symlinks=True)
    finally:
        os.close(root)


def atomic_write_text(path, text: str) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)


def strict_json(data):
    """``data`` with every non-finite float replaced by null, and a top-level "non_finite" object
    naming each replaced value's path and what it was ("nan", "inf", "-inf"): JSON that strict
    parsers read (RFC 8259 has no NaN or Infinity). numpy scalars and arrays become plain numbers
    and lists."""
    replaced = {}

    def clean(v, where):
        if isinstance(v, dict):
            return {k: clean(x, f"{where}.{k}" if where else str(k)) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x, f"{where}[{i}]") for i, x in enumerate(v)]
        if hasattr(v, "tolist") and not isinstance(v, (bool, str)):
            return clean(v.tolist(), where)
        if isinstance(v, float) and not math.isfinite(v):
            replaced[where] = "nan" if v != v else ("inf" if v > 0 else "-inf")
            return None
        return v

    out = clean(data, "")
    if replaced and isinstance(out, dict):
        out["non_finite"] = replaced
    return out


def atomic_write_json(path, data) -> None:
    """``data`` as strict JSON (``strict_json``), written atomically."""
    atomic_write_text(
        path, json.dumps(strict_json(data), indent=2, sort_keys=False, allow_nan=False) + "\n"
    )


def atomic_savefig(fig, path, **kwargs) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format=os.path.splitext(os.fspath(path))[1].lstrip(".") or "png", **kwargs)
