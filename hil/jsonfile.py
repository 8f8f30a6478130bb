"""Cache files written whole or not at all: one JSON document per file.

:func:`write_json_atomic` writes a temporary file beside the target and renames it over the
target (``os.replace``), so a reader sees the old document or the new one, never half of one.
A writer killed between the two leaves its temporary file; each write removes the ones older
than ``stale_s`` (a live writer's is younger). Used by the design cache
(:mod:`controllers.cache`), the protocol summary cache (:mod:`hil.protocol.summary`) and the
kernel cache's side files (:mod:`hil.native`, whose libraries' temporary files are named to
match and are swept with them).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

__all__ = ["STALE_TMP_S", "TMP_SUFFIX", "write_json_atomic"]

#: A temporary file older than this (s, by its mtime) is a killed writer's: removed.
STALE_TMP_S = 3600.0
#: How every temporary file of :func:`write_json_atomic` is named: ``.<stem>.<random>.tmp``.
TMP_SUFFIX = ".tmp"


def write_json_atomic(path: Path, doc: Any, *, stale_s: float = STALE_TMP_S) -> None:
    """Write ``doc`` as JSON to ``path`` atomically, creating the folder; first remove the
    folder's temporary files older than ``stale_s`` s.

    :raises OSError: the folder or the file cannot be written (nothing is left behind).
    """
    folder = path.parent
    folder.mkdir(parents=True, exist_ok=True)
    now = time.time()
    for old in folder.glob(f".*{TMP_SUFFIX}"):
        with contextlib.suppress(OSError):
            if now - old.stat().st_mtime > stale_s:
                old.unlink()
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=f".{path.stem}.", suffix=TMP_SUFFIX)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(doc, f)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
