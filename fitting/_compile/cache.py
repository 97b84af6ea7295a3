"""The package's one mutable state: ``CACHE``, the store of compiled programs of this process."""

from __future__ import annotations

import dataclasses
import hashlib
import os
import pathlib

import jax
from jaxlib import version as jaxlib_version

ROOT = pathlib.Path(__file__).resolve().parents[2]
SOURCES = ("fitting", "viscoimpact_jax")


@dataclasses.dataclass
class ProgramCache:
    """Where this process stores and loads compiled programs (``fitting._compile.stored``).

    folder: the programs' folder (None: storing is off); loaded: key -> the program loaded or
    compiled in this process; key: the folder's sealing key, read once; unwritable: folders found
    unwritable (one warning each); digest: the digest of the jax and jaxlib versions and of every
    source file of both packages, computed once."""

    folder: str | None = None
    loaded: dict = dataclasses.field(default_factory=dict)
    key: bytes | None = None
    unwritable: set = dataclasses.field(default_factory=set)
    digest: str | None = None

    def enable(self, folder) -> None:
        """Store and load programs under ``folder``/programs (None: off); forget what was loaded."""
        self.folder = None if folder is None else os.path.join(folder, "programs")
        self.loaded = {}
        self.key = None

    def source_digest(self) -> str:
        """SHA-256 of the jax and jaxlib versions and of each source file (path and bytes) of both
        packages, subpackages included: an edited package never runs a program an older one
        stored."""
        if self.digest is None:
            h = hashlib.sha256(f"{jax.__version__} {jaxlib_version.__version__}".encode())
            for pkg in SOURCES:
                for f in sorted((ROOT / pkg).rglob("*.py")):
                    h.update(f.relative_to(ROOT).as_posix().encode() + b"\0" + f.read_bytes())
            self.digest = h.hexdigest()
        return self.digest


CACHE = ProgramCache()
