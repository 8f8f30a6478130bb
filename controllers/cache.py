"""A checked on-disk cache for designs that take more than a few tens of ms (H∞, dlqr, ranges).

An entry is one JSON file named by the SHA-256 of its *key*: the design's inputs, the versions
of the numerical libraries (numpy, scipy, python-control, and slycot or its absence), and the
digest of the source files that compute it (so an edit of the design code is a different key,
never a stale hit). The file carries its own key and the
SHA-256 of its payload; an entry whose key or digest does not match, or that does not parse,
is rebuilt and rewritten, never trusted. Writes are atomic (temp file + ``os.replace``), so a
process killed mid-write leaves no half entry; stale temp files are removed on the next write.

Payloads are JSON (integers, floats, strings, lists, dicts): Python's float repr round-trips
exactly, so a cached design is bit-identical to a fresh one. No pickle: a cache folder is
data, not code.

Location: ``$HILGATE_DESIGN_CACHE``, else ``$XDG_CACHE_HOME/hilgate/designs``, else
``~/.cache/hilgate/designs``. ``HILGATE_DESIGN_CACHE=off`` disables it (always rebuild).

``HILGATE_DESIGN_BLAS_THREADS=N`` runs a build with N BLAS threads (``threadpoolctl``; for
machines that build designs in several processes at once); unset or ``0`` leaves the libraries'
own count. Not limited by default: on the 2-vCPU machine a cold UGV build took the same CPU
with one thread and 2.3 s more wall (``benchmarks/bench_design_threads.py``, 2026-12-17, load
~2; docs/benchmarks.md).

The thread count is **not** part of the key: a design whose numbers would depend on it must
not depend on it. The UGV and CMG builds run on one BLAS thread whatever this variable says,
each in a realization whose integers do not move under last-bit changes (the UGV's canonical
balanced one, :mod:`rigs.ugv.realize`; the CMG's canonical modal one,
:func:`rigs.cmg.firmware.canonical_coordinates`). ``tests/test_ugv_design_threads.py`` and
``tests/test_cmg_design_threads.py`` check each in fresh processes (default threads, one
thread, pinned to one CPU).
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import sys
import time
from collections.abc import Callable, Iterable, Mapping
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

from hil.errors import ConfigError
from hil.jsonfile import write_json_atomic

__all__ = ["CacheResult", "blas_threads", "cache_dir", "cached_design", "source_digest"]

log = logging.getLogger(__name__)

FORMAT = 1
#: the libraries a design's floats can depend on; slycot too: python-control takes its paths
#: (minreal, conversions) when it is installed, and the CMG's design came out another way
#: without it (payload 664c69c2 against 2dd9a6c5, 2026-12-18) — a runtime-only install has no
#: slycot, a test install has, and the two share the cache folder
_LIBS = ("numpy", "scipy", "control", "slycot")
_STALE_TMP_S = 3600.0


def cache_dir() -> Path | None:
    """The cache folder, or None when the cache is off (``HILGATE_DESIGN_CACHE=off``)."""
    env = os.environ.get("HILGATE_DESIGN_CACHE")
    if env is not None:
        return None if env.strip().lower() in ("off", "0", "") else Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "hilgate" / "designs"


def source_digest(modules: Iterable[str]) -> str:
    """SHA-256 over the source files of ``modules`` (dotted names), without importing them."""
    import importlib.util

    h = hashlib.sha256()
    for name in sorted(set(modules)):
        spec = importlib.util.find_spec(name)
        origin = spec.origin if spec is not None else None
        h.update(name.encode() + b"\0")
        if origin and os.path.isfile(origin):
            h.update(Path(origin).read_bytes())
    return h.hexdigest()


def _versions() -> dict[str, str]:
    out = {"python": sys.version.split()[0]}
    for lib in _LIBS:
        try:
            out[lib] = metadata.version(lib)
        except metadata.PackageNotFoundError:
            out[lib] = "absent"
    return out


def _digest(payload: Any) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


@dataclass(frozen=True)
class CacheResult:
    """A design payload and where it came from (``"hit"``, ``"built"``, ``"rebuilt"``)."""

    payload: Any
    status: str
    path: Path | None
    build_s: float


def cached_design(name: str, inputs: Mapping[str, Any], modules: Iterable[str],
                  build: Callable[[], Any]) -> CacheResult:
    """The payload of design ``name`` for ``inputs``, from the cache or from ``build()``.

    :param name: a short label (file name prefix, log lines).
    :param inputs: JSON-able inputs of the design (parameters, sample time...).
    :param modules: dotted module names whose source computes the design (part of the key).
    :param build: computes the payload (JSON-able) when there is no valid entry.
    """
    key = {"format": FORMAT, "name": name, "inputs": inputs, "versions": _versions(),
           "source": source_digest(modules)}
    key_hash = _digest(key)
    folder = cache_dir()
    path = folder / f"{name}-{key_hash[:32]}.json" if folder is not None else None
    status = "built"
    if path is not None and path.is_file():
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
            if doc.get("key") == key and doc.get("digest") == _digest(doc.get("payload")):
                return CacheResult(doc["payload"], "hit", path, 0.0)
            log.warning("design cache %s: key or digest mismatch, rebuilding", path)
        except (OSError, ValueError, AttributeError) as exc:
            log.warning("design cache %s unreadable (%s), rebuilding", path, exc)
        status = "rebuilt"
    t0 = time.monotonic()
    with blas_threads():
        payload = build()
    build_s = time.monotonic() - t0
    if path is not None:
        _write(path, {"key": key, "digest": _digest(payload), "payload": payload})
    return CacheResult(payload, status, path, build_s)


def blas_threads() -> AbstractContextManager[object]:
    """A context limiting the BLAS thread pools to ``$HILGATE_DESIGN_BLAS_THREADS`` while a
    design is built (unset or ``0``: no limit).

    :raises ConfigError: the variable is not a count >= 0.
    """
    raw = os.environ.get("HILGATE_DESIGN_BLAS_THREADS", "0").strip()
    try:
        n = int(raw)
        if n < 0:
            raise ValueError
    except ValueError:
        raise ConfigError(f"HILGATE_DESIGN_BLAS_THREADS must be a count >= 0, got {raw!r}") \
            from None
    if n == 0:
        return nullcontext()
    # scipy ships its own OpenBLAS, loaded with scipy.linalg; threadpoolctl limits the pools
    # loaded when it is entered, so load it first (a design build imports it anyway)
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_limits

    limit: AbstractContextManager[object] = threadpool_limits(limits=n, user_api="blas")
    return limit


def _write(path: Path, doc: Mapping[str, Any]) -> None:
    try:
        write_json_atomic(path, dict(doc), stale_s=_STALE_TMP_S)
    except OSError as exc:  # a read-only home must not stop a run: the design is in memory
        log.warning("design cache %s not written: %s", path, exc)
