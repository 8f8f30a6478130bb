"""Atomic JSON cache files: written whole, a killed writer's temporary files swept by the next
write (the design cache and the protocol summary cache both)."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pytest

from hil.jsonfile import STALE_TMP_S, write_json_atomic
from hil.protocol.summary import read_entry, write_entry


def _aged(path: Path, age_s: float) -> Path:
    path.write_text("{\"half\": ")  # what a writer killed mid-write leaves
    t = time.time() - age_s
    os.utime(path, (t, t))
    return path


def test_written_whole_and_stale_temporaries_swept(tmp_path: Path) -> None:
    folder = tmp_path / "c"
    folder.mkdir()
    old = _aged(folder / ".entry.abc123.tmp", STALE_TMP_S + 60)
    young = _aged(folder / ".other.def456.tmp", 5)  # a live writer's: kept
    write_json_atomic(folder / "entry.json", {"x": [1, 2.5]})
    assert json.loads((folder / "entry.json").read_text()) == {"x": [1, 2.5]}
    assert not old.exists() and young.exists()
    assert sorted(p.name for p in folder.iterdir()) == [".other.def456.tmp", "entry.json"]


def test_a_failed_write_leaves_no_temporary_and_the_old_entry(tmp_path: Path) -> None:
    target = tmp_path / "entry.json"
    write_json_atomic(target, {"v": 1})
    with pytest.raises(TypeError):
        write_json_atomic(target, {"v": object()})  # not JSON: fails mid-write
    assert json.loads(target.read_text()) == {"v": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["entry.json"]


def test_protocol_cache_sweeps_a_killed_writers_file(tmp_path: Path) -> None:
    folder = tmp_path / "protocol"
    folder.mkdir()
    old = _aged(folder / ".k.0a1b2c.tmp", STALE_TMP_S * 2)
    write_entry(folder / "k.json", "k", {"a": 1})
    assert read_entry(folder / "k.json", "k") == {"a": 1}
    assert not old.exists()
