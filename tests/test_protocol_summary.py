"""The protocol summary (:mod:`hil.protocol.summary`): what the codec reads of the DBC files,
from a checked cache entry. The cached summary is the one cantools gives, a stale, torn or
edited entry is rebuilt (never trusted), a process with a warm cache does not import
cantools, and ``rig.dbc`` from its cache is the text cantools writes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from hil.errors import ProtocolError
from hil.protocol import summary as S
from hil.protocol.codec import Codec, load_database
from hil.protocol.rigdbc import cached_rig_dbc_text, rig_dbc_text

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    folder = tmp_path / "protocol"
    monkeypatch.setenv("HILGATE_PROTOCOL_CACHE", str(folder))
    S.protocol_summary.cache_clear()
    yield folder
    S.protocol_summary.cache_clear()


def test_the_cached_summary_is_the_one_cantools_gives(cache: Path) -> None:
    fresh = S.protocol_summary()  # built from cantools, written
    entries = list(cache.glob("*.json"))
    assert len(entries) == 1 and entries[0].stem == fresh.key
    S.protocol_summary.cache_clear()
    cached = S.protocol_summary()  # read back
    assert cached == fresh
    assert cached.messages == S.summarize(load_database()).messages
    assert any(m.plan is not None and m.exact for m in cached.messages)


@pytest.mark.parametrize("damage", ["torn", "edited payload", "other key", "not json"])
def test_a_damaged_entry_is_rebuilt_not_trusted(cache: Path, damage: str) -> None:
    good = S.protocol_summary()
    path = cache / f"{good.key}.json"
    doc = json.loads(path.read_text())
    if damage == "torn":
        path.write_text(path.read_text()[: len(path.read_text()) // 2])
    elif damage == "edited payload":  # a range widened by hand, digest left as it was
        doc["payload"]["messages"][0]["signals"][0][5] = 1e9
        path.write_text(json.dumps(doc))
    elif damage == "other key":
        doc["key"] = "0" * 64
        path.write_text(json.dumps(doc))
    else:
        path.write_text("{not json")
    S.protocol_summary.cache_clear()
    again = S.protocol_summary()
    assert again == good
    assert json.loads(path.read_text())["sha256"] == S._digest(S._to_json(good))  # rewritten


def test_the_key_follows_the_dbc_text(cache: Path) -> None:
    sources = S.dbc_sources()
    edited = [(sources[0][0], sources[0][1] + "\n"), *sources[1:]]
    assert S._key(edited) != S._key(sources)


def test_off_and_an_unwritable_folder_still_give_the_summary(tmp_path: Path,
                                                            monkeypatch: pytest.MonkeyPatch
                                                            ) -> None:
    want = S.summarize(load_database()).messages
    monkeypatch.setenv("HILGATE_PROTOCOL_CACHE", "off")
    S.protocol_summary.cache_clear()
    try:
        assert S.protocol_summary().messages == want
        blocker = tmp_path / "file"
        blocker.write_text("")  # a file where the folder would be: nothing can be written
        monkeypatch.setenv("HILGATE_PROTOCOL_CACHE", str(blocker / "protocol"))
        S.protocol_summary.cache_clear()
        assert S.protocol_summary().messages == want
    finally:
        S.protocol_summary.cache_clear()


def test_a_codec_from_the_summary_encodes_and_decodes_as_one_from_cantools(cache: Path) -> None:
    summary_codec = Codec()
    cantools_codec = Codec(load_database())
    for m in summary_codec.messages:
        signals = {s.name: int(s.minimum or 0) for s in m.signals}
        a = summary_codec.encode(m.name, 2, **signals)
        b = cantools_codec.encode(m.name, 2, **signals)
        assert (a.arbitration_id, bytes(a.data), a.is_fd) == \
            (b.arbitration_id, bytes(b.data), b.is_fd)
        assert summary_codec.decode(b) == cantools_codec.decode(a)
    m = summary_codec.messages[0]
    big = {s.name: int(s.maximum or 0) + 1 for s in m.signals}
    with pytest.raises(ProtocolError, match="cannot encode"):  # cantools' refusal, lazily
        summary_codec.encode(m.name, 1, **big)


def test_a_warm_process_starts_without_cantools(cache: Path) -> None:
    """A node process's path: the codec, then a frame encoded and decoded."""
    code = ("import sys; from hil.protocol.codec import Codec; c = Codec(); "
            "m = c.encode('MOTOR_SPEED', 1, seq=1, counts=-2, flags=0); "
            "import can; p = can.Message(arbitration_id=m.arbitration_id, data=m.data, "
            "is_extended_id=False); "
            "assert c.decode(p)['counts'] == -2; print('cantools' in sys.modules)")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HILGATE_PROTOCOL_CACHE": str(cache)}
    cold = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=120, check=True)
    warm = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env=env, timeout=120, check=True)
    assert cold.stdout.split() == ["True"]  # it built the entry with cantools
    assert warm.stdout.split() == ["False"]


@pytest.mark.parametrize("nodes,period", [({1: "motor_module"}, 1.0),
                                          ({1: "os4_imu", 5: "os4_attitude"}, 2.0)])
def test_rig_dbc_from_the_cache_is_the_text_cantools_writes(
        cache: Path, nodes: dict[int, str], period: float) -> None:
    want = rig_dbc_text(nodes, period_ms=period)
    assert cached_rig_dbc_text(nodes, period_ms=period) == want  # built, written
    assert len(list(cache.glob("rigdbc-*.json"))) >= 1
    assert cached_rig_dbc_text(nodes, period_ms=period) == want  # read back
    assert cached_rig_dbc_text(nodes, period_ms=period * 2) != want  # another period
