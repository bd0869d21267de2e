"""The JIT-built C++ extensions' one loader (render/cpp_backend.py, query/native.py): cache keys, folders, build.

Each extension is compiled at first use with ``torch.utils.cpp_extension.load`` into
``$XDG_CACHE_HOME/opengs_fusion/torch_extensions/<prefix><key>`` (default ``~/.cache/...``); the key hashes the
sources, the compiler flags, the CPU flags of ``/proc/cpuinfo``, the torch/Python versions, torch's install folder
and the ``ninja`` binary on ``PATH``, so a cached binary is never loaded on a CPU or a torch it was not built for,
and two virtual environments (or two ninjas) do not rebuild over each other's build files (the generated build file
names each torch's include folders). A first build
(about a minute on 2 cores) is announced on stderr. A failed build is remembered for the process.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
import os
import platform
import shutil
import sys
import threading
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType


def cpu_flags() -> str:
    """The ``flags`` line of /proc/cpuinfo (or the platform's processor string where there is none)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def ninja_binary() -> str:
    """The ``ninja`` that torch's JIT build will run (the first on ``PATH``, resolved; "" when there is none)."""
    found = shutil.which("ninja")
    return str(Path(found).resolve()) if found else ""


def _has_binary(build_dir: Path) -> bool:
    """Whether a build folder holds a compiled extension."""
    return any(build_dir.glob("*.so"))


def build_key(csrc: Path, sources: Sequence[str], flags: Sequence[str]) -> str:
    """Hash of the sources + compiler flags + CPU flags + torch/Python versions + torch's folder + the ninja binary
    (16 hex digits).

    The ninja binary is part of it because ninja versions record a command's hash differently in ``.ninja_log``
    (1.11 and 1.13 on the same ``build.ninja``): processes that find different ninjas on ``PATH`` (an activated
    virtual environment's pip ninja, the system's) would otherwise rebuild over each other's build, silently, for a
    minute each time."""
    import torch

    h = hashlib.sha256()
    for name in sources:
        h.update((csrc / name).read_bytes())
    h.update(" ".join(flags).encode())
    h.update(cpu_flags().encode())
    h.update(torch.__version__.encode())
    h.update(str(Path(torch.__file__).resolve().parent).encode())
    h.update(sys.version.encode())
    h.update(ninja_binary().encode())
    return h.hexdigest()[:16]


def cache_root() -> Path:
    """``$XDG_CACHE_HOME/opengs_fusion/torch_extensions`` (default ``~/.cache/...``)."""
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "opengs_fusion" / "torch_extensions"


@dataclasses.dataclass
class JitExtension:
    """One C++ extension, built (or loaded from the cache) at most once per process, thread-safe.

    Attributes:
        label: what the error message calls it ("C++ rasteriser", "native similarity").
        module_name: prefix of the Python module name; the build key is appended.
        dir_prefix: prefix of the cache folder name before the key ("" or e.g. "sim_").
        csrc: folder of the sources.
        sources: file names hashed into the key; the first one is compiled (the others are its headers).
        cflags, ldflags: compiler and linker flags (part of the key).
        include_csrc: add ``csrc`` to the include path (for headers next to the source).
        disable_env: environment variable that, set to "0", disables the build (None: no such switch).
        warn_to: logger that gets a warning "<error>; <fallback_note>" on a failed build (None: only raised).
        fallback_note: the end of that warning (what the caller does instead).
        module, error: the loaded module, or the reason the build failed (None until the first ``load``).
    """

    label: str
    module_name: str
    dir_prefix: str
    csrc: Path
    sources: tuple[str, ...]
    cflags: tuple[str, ...]
    ldflags: tuple[str, ...]
    include_csrc: bool = False
    disable_env: str | None = None
    warn_to: logging.Logger | None = None
    fallback_note: str = ""
    module: ModuleType | None = None
    error: str | None = None
    _lock: threading.Lock = dataclasses.field(default_factory=threading.Lock, repr=False)

    def key(self) -> str:
        """:func:`build_key` of this extension's sources and flags (16 hex digits)."""
        return build_key(self.csrc, self.sources, [*self.cflags, *self.ldflags])

    def build_dir(self) -> Path:
        """Cache folder of the compiled extension for this machine."""
        return cache_root() / f"{self.dir_prefix}{self.key()}"

    def load(self) -> ModuleType:
        """Build (first use) or load the cached extension. Raises RuntimeError with the reason on failure."""
        with self._lock:
            if self.module is not None:
                return self.module
            if self.error is not None:
                raise RuntimeError(self.error)
            if self._disabled():
                self.error = f"{self.label} disabled by {self.disable_env}=0"
                raise RuntimeError(self.error)
            try:
                self.module = self._build()
            except Exception as exc:  # compiler missing, ninja missing, build error, source missing
                self.error = f"{self.label} build failed: {type(exc).__name__}: {str(exc).strip().splitlines()[-1:]}"
                if self.warn_to is not None:
                    self.warn_to.warning("%s; %s", self.error, self.fallback_note)
                raise RuntimeError(self.error) from exc
            return self.module

    def needs_build(self) -> bool:
        """True when the next :meth:`load` will compile (nothing loaded or failed yet, no binary in the cache, not
        disabled): a caller can say so before the minute it takes."""
        if self.module is not None or self.error is not None or self._disabled():
            return False
        try:
            return not _has_binary(self.build_dir())
        except OSError:
            return True

    def _disabled(self) -> bool:
        return self.disable_env is not None and os.environ.get(self.disable_env, "1") == "0"

    def is_available(self) -> bool:
        """True when the extension builds (or is already built) on this machine."""
        try:
            self.load()
        except RuntimeError:
            return False
        return True

    def _build(self) -> ModuleType:
        from torch.utils import cpp_extension

        key = self.key()
        out = self.build_dir()
        if not _has_binary(out):
            print(f"building the {self.label} (first use with this torch on this machine, about a minute) in {out}",
                  file=sys.stderr, flush=True)
        elif (out / "lock").exists():  # torch's build lock: another process is (re)building it; torch waits silently
            print(f"waiting for another process that is building the {self.label} in {out}", file=sys.stderr,
                  flush=True)
        out.mkdir(parents=True, exist_ok=True)
        src = self._stage_sources(out / "src")
        return cpp_extension.load(
            name=f"{self.module_name}_{key}",
            sources=[str(src / self.sources[0])],
            extra_cflags=list(self.cflags),
            extra_ldflags=list(self.ldflags),
            extra_include_paths=[str(src)] if self.include_csrc else None,
            build_directory=str(out),
            verbose=False,
        )

    def _stage_sources(self, dst: Path) -> Path:
        """Copy the sources into the cache folder and build from there.

        torch's JIT rebuilds whenever the source paths in the build command change, so two checkouts of the same
        sources (a clone for CI, a second worktree) would rebuild over each other's cache; building from one copy per
        key keeps the command identical. Each file is replaced atomically, and only when its bytes differ.
        """
        dst.mkdir(parents=True, exist_ok=True)
        for name in self.sources:
            data = (self.csrc / name).read_bytes()
            target = dst / name
            if target.is_file() and target.read_bytes() == data:
                continue
            tmp = target.with_name(f".{name}.{os.getpid()}.tmp")
            tmp.write_bytes(data)
            os.replace(tmp, target)
        return dst


def prebuild() -> dict[str, str]:
    """Build (or find in the cache) every JIT extension of the project now, so that no first render or first query
    waits for a compiler; the install recipe runs it. Returns {label: "ok" | the reason it failed} (a failure is
    not fatal: each caller falls back to its pure-torch path)."""
    from opengs_fusion.query import native
    from opengs_fusion.render import cpp_backend

    status = {}
    for ext in (cpp_backend.EXTENSION, native.EXTENSION):
        try:
            ext.load()
            status[ext.label] = "ok"
        except RuntimeError as e:
            status[ext.label] = str(e)
    return status


if __name__ == "__main__":
    for label, state in prebuild().items():
        print(f"{label}: {state}")
