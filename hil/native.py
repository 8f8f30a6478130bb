"""Kernels in C: a hot step built once per machine and called through :mod:`ctypes`, with
the Python code it mirrors as the reference and the fallback.

Two kinds use it: a rig's plant integrator (:func:`load_kernel`, a C file shipped with the
rig) and a firmware's frozen integer program (:func:`load_c` of the C that
:mod:`controllers.fixedpoint.cexport` generates; :mod:`controllers.fixedpoint.native`).

A plant's fixed-step integrator is most of a plant step (the CMG's RK4 was 28 µs of a
lockstep step on the 2-vCPU EPYC, 2026-12-18). A rig may ship the same step in C beside its
Python: expression for expression, in the same order, so the state is the same to the last bit
(IEEE double arithmetic, no contraction into fused multiply-adds, no built-in rewrites such as
``sin`` + ``cos`` → ``sincos``, and libm's ``sin``, ``cos`` and ``tanh``, the ones Python's
:mod:`math` calls). The rig's tests compare the two step for step; whether a run took the
kernel changes its speed, never its numbers.

:func:`load_c` compiles C files given as text with the C compiler (``$CC``, else ``cc``) into
a shared library in the kernel cache and loads it. Nothing is trusted that was not checked: an
entry is named by a hash of the files' names and texts, the flags, the compiler (its path, size
and modification time) and the platform, and carries the SHA-256 of its library in a side
file; a library whose bytes do not match, or that does not load, is rebuilt (one that is
checked but lacks the function asked for is not: the same source would give it again; the
caller's Python step runs, with a warning). Writes are atomic (temporary file, then rename),
so concurrent builds are safe; a killed builder's temporary files are removed by a later
build once an hour old (:func:`hil.jsonfile.write_json_atomic`).
Location: ``$HILGATE_NATIVE_CACHE``, else ``$XDG_CACHE_HOME/hilgate/native``, else
``~/.cache/hilgate/native``. ``HILGATE_NATIVE=off`` never loads a kernel (the Python step
runs). No compiler, a failed build or an unwritable folder: one warning in the log, and the
Python step runs.

The first build takes about 0.07–0.17 s per kernel (gcc 12, 2-vCPU AMD EPYC, 2026-12-18);
later processes load the cached library in about 1 ms.
"""

from __future__ import annotations

import ctypes
import hashlib
import importlib.resources
import json
import logging
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from functools import cache
from pathlib import Path
from typing import Any

from hil.jsonfile import write_json_atomic

__all__ = ["CFLAGS", "KERNEL_FORMAT", "cache_dir", "kernel_key", "load_c", "load_kernel",
           "void_function"]

log = logging.getLogger(__name__)

#: Bumped when the entry layout or the build rules change.
KERNEL_FORMAT = 1
#: The flags every kernel is built with: strict IEEE double (no fast-math, no FMA contraction,
#: no rewrites of libm calls), position-independent, C99.
CFLAGS = ("-O2", "-std=c99", "-fPIC", "-shared", "-ffp-contract=off", "-fno-fast-math",
          "-fno-builtin", "-fno-strict-aliasing")
#: A build slower than this (s) is abandoned (the Python step runs).
BUILD_TIMEOUT_S = 60.0


def cache_dir() -> Path | None:
    """The kernel cache folder, or None when kernels are off (``HILGATE_NATIVE=off``)."""
    if os.environ.get("HILGATE_NATIVE", "").strip().lower() in ("off", "0", "no", "false"):
        return None
    env = os.environ.get("HILGATE_NATIVE_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "hilgate" / "native"


def _compiler() -> tuple[str, str] | None:
    """The C compiler's resolved path and its identity (path, size, mtime), or None."""
    cc = os.environ.get("CC", "").strip() or "cc"
    path = shutil.which(cc)
    if path is None:
        return None
    real = os.path.realpath(path)
    try:
        st = os.stat(real)
    except OSError:
        return None
    return real, f"{real}:{st.st_size}:{st.st_mtime_ns}"


def kernel_key(files: tuple[tuple[str, str], ...], compiler_id: str) -> str:
    """The cache key of a kernel: a hash of everything its library depends on (the files'
    names and texts, the flags, the compiler, the platform)."""
    h = hashlib.sha256()
    for part in (str(KERNEL_FORMAT), *(x for f in files for x in f), " ".join(CFLAGS),
                 compiler_id, platform.machine(), sys.platform):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()[:20]


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _try_load(lib_path: Path, meta_path: Path, key: str) -> ctypes.CDLL | None:
    """The cached library if its side file names this key and its bytes' SHA-256, and it
    loads."""
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        if meta.get("key") != key or meta.get("sha256") != _sha256(lib_path):
            return None
        return ctypes.CDLL(str(lib_path))
    except (OSError, ValueError, AttributeError, TypeError):
        return None


def _with_symbol(lib: ctypes.CDLL, name: str, symbol: str) -> ctypes.CDLL | None:
    """``lib`` if it exports ``symbol``; else None and a warning. A checked library without it
    is not rebuilt: the same source gives the same library (a caller's mistake, not damage)."""
    if hasattr(lib, symbol):
        return lib
    log.warning("native kernel %s: the library has no function %s: the Python step runs",
                name, symbol)
    return None


def _build(files: tuple[tuple[str, str], ...], main: str, cc: str, folder: Path,
           lib_path: Path, meta_path: Path, key: str) -> None:
    """Compile ``files`` (``main`` the one to compile) into ``lib_path`` and write its side
    file, both atomically.

    :raises OSError: the folder cannot be written or the compiler cannot be run.
    :raises subprocess.SubprocessError: the build failed or timed out.
    """
    folder.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{lib_path.stem}.", suffix=".so.tmp")
    os.close(fd)
    try:
        with tempfile.TemporaryDirectory(prefix="hilgate-kernel-") as work:
            for fname, text in files:
                Path(work, fname).write_text(text, encoding="utf-8")
            proc = subprocess.run([cc, *CFLAGS, "-o", tmp, str(Path(work, main)), "-lm"],
                                  capture_output=True, text=True, timeout=BUILD_TIMEOUT_S,
                                  check=False)
        if proc.returncode != 0:
            last = (proc.stderr.strip().splitlines() or [f"exit {proc.returncode}"])[-1]
            raise subprocess.SubprocessError(f"{cc} failed: {last}")
        digest = _sha256(Path(tmp))
        os.replace(tmp, lib_path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    # the side file last, by the cache's one atomic JSON write; it also removes the temporary
    # files (``.*.tmp``, the library's too) that a killed builder left an hour ago or more
    write_json_atomic(meta_path, {"key": key, "sha256": digest, "source": main,
                                  "cflags": list(CFLAGS)})


@cache
def load_kernel(package: str, source: str, symbol: str) -> ctypes.CDLL | None:
    """The kernel ``source`` of ``package`` (a C file shipped with it): :func:`load_c` of its
    text. None when kernels are off or it cannot be built (the caller then runs its Python
    step, which gives the same numbers).

    :param package: the package holding the C file (``"rigs.cmg"``).
    :param source: its file name (``"plant_kernel.c"``).
    :param symbol: a function the library must export (checked at load).
    """
    if cache_dir() is None:
        return None
    try:
        text = (importlib.resources.files(package) / source).read_text(encoding="utf-8")
    except OSError as exc:
        log.warning("native kernel %s/%s: cannot read its source (%s): the Python step runs",
                    package, source, exc)
        return None
    return load_c(f"{package.replace('.', '_')}_{Path(source).stem}", ((source, text),),
                  source, symbol)


def void_function(package: str, source: str, symbol: str) -> Any:
    """The ``void`` function ``symbol`` of :func:`load_kernel` (its ``restype`` None; called
    without ``argtypes``, which is faster: arrays pass as pointers, floats as
    ``ctypes.c_double``), or None (no kernel: the caller's Python step runs)."""
    lib = load_kernel(package, source, symbol)
    if lib is None:
        return None
    fn = getattr(lib, symbol)
    fn.restype = None
    return fn


@cache
def load_c(name: str, files: tuple[tuple[str, str], ...], main: str,
           symbol: str) -> ctypes.CDLL | None:
    """Build (or take from the cache) and load the library of ``files``; None when kernels
    are off, there is no compiler, or the build fails (one warning in the log).

    :param name: the entry's name in the cache (a hash follows it).
    :param files: (file name, text) of every file the build reads (headers too).
    :param main: the file to compile.
    :param symbol: a function the library must export (checked at load).
    """
    folder = cache_dir()
    if folder is None:
        return None
    found = _compiler()
    if found is None:
        log.warning("native kernel %s: no C compiler ($CC or cc): the Python step runs", name)
        return None
    cc, cc_id = found
    key = kernel_key(files, cc_id)
    stem = f"{name}-{key}"
    lib_path, meta_path = folder / f"{stem}.so", folder / f"{stem}.json"
    lib = _try_load(lib_path, meta_path, key)
    if lib is not None:
        return _with_symbol(lib, name, symbol)
    try:
        _build(files, main, cc, folder, lib_path, meta_path, key)
    except (OSError, subprocess.SubprocessError) as exc:
        log.warning("native kernel %s: build failed (%s): the Python step runs", name, exc)
        return None
    lib = _try_load(lib_path, meta_path, key)
    if lib is None:
        log.warning("native kernel %s: the built library does not load: the Python step runs",
                    name)
        return None
    return _with_symbol(lib, name, symbol)
