"""What the codec reads of the DBC files, kept on disk so a process starts without cantools.

Every rig process (plant, node, gateway, the run itself) builds a
:class:`~hil.protocol.codec.Codec`. Importing cantools and parsing the shipped DBC files with
it took 0.15 s of CPU per process on the 2-vCPU AMD EPYC (2026-12-17, quiet; 0.3 s under
load), five processes per ``hil run``, about a sixth of the README command's CPU, while the
codec's frame paths read only a few facts per message: name, ID, length, format, senders, and
each signal's bit field and range (its *bit plan*, :func:`bit_plan`).
:func:`protocol_summary` gives those facts as frozen values, from a checked cache entry when
there is one, else from cantools (and writes the entry). cantools is still loaded, lazily,
where a message needs it (one the bit plan does not cover, an exact refusal message) and by
what needs the database itself (``rig.dbc`` on a cache miss).

The cache follows :mod:`controllers.cache`'s rules: an entry is one JSON file named by the
SHA-256 of its key (the summary format, the cantools version, this module's and the codec's
source, and every DBC file's name and text) and carries that key and the SHA-256 of its
payload; an entry that does not parse or whose key or digest does not match is rebuilt, never
trusted; writes are atomic. Location: ``$HILGATE_PROTOCOL_CACHE``, else
``$XDG_CACHE_HOME/hilgate/protocol``, else ``~/.cache/hilgate/protocol``;
``HILGATE_PROTOCOL_CACHE=off`` always reads the DBC files with cantools. A folder that cannot
be written only costs the parse, every time.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.resources
import json
import os
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.errors import ProtocolError
from hil.jsonfile import write_json_atomic
from hil.registry import rig_files

if TYPE_CHECKING:
    import cantools.database

__all__ = ["MessageInfo", "PlanSignal", "ProtocolSummary", "SignalInfo", "bit_plan",
           "cache_folder", "dbc_sources", "exact", "load_database", "protocol_summary",
           "read_entry", "summarize", "write_entry"]

FORMAT = 1

# A signal of the bit plan: name, start bit, length, signed, raw minimum, raw maximum.
PlanSignal = tuple[str, int, int, bool, int, int]


@dataclass(frozen=True)
class SignalInfo:
    """One DBC signal: name, start bit, length (bits), signedness, DBC range (raw; None when
    the file gives none)."""

    name: str
    start: int
    length: int
    is_signed: bool
    minimum: float | None
    maximum: float | None


@dataclass(frozen=True)
class MessageInfo:
    """One DBC message at its base ID (node 0), as the codec and the rig's tools read it.

    :param length: data bytes; :param plan: the bit plan (:func:`bit_plan`), None when cantools
        must encode and decode the message; :param exact: every value the codec accepts
        decodes back to itself (:func:`exact`).
    """

    name: str
    frame_id: int
    length: int
    is_fd: bool
    is_extended_frame: bool
    senders: tuple[str, ...]
    signals: tuple[SignalInfo, ...]
    plan: tuple[PlanSignal, ...] | None
    exact: bool


@dataclass(frozen=True)
class ProtocolSummary:
    """Every message of a protocol database; ``key`` names the sources it was made from."""

    key: str
    messages: tuple[MessageInfo, ...]


def bit_plan(msg: Any) -> tuple[PlanSignal, ...] | None:
    """The shift-and-mask plan of a cantools message, or None when cantools must do it.

    Why by hand: cantools' checked ``encode`` costs about 5 µs per frame here and its decode
    2 µs; a lockstep step moves several frames through each process, so that was a tenth of the
    step budget. The plan covers what the shipped protocol uses — little-endian integer
    signals, factor 1, offset 0, no multiplexing — and gives the same bytes and the same
    refusals (a test compares both on every frame); any other message keeps using cantools.
    """
    if msg.is_multiplexed():
        return None
    plan: list[PlanSignal] = []
    for sig in msg.signals:
        if (sig.byte_order != "little_endian" or sig.is_float or sig.scale != 1
                or sig.offset != 0 or sig.minimum is None or sig.maximum is None
                or sig.minimum != int(sig.minimum) or sig.maximum != int(sig.maximum)):
            return None
        plan.append((sig.name, sig.start, sig.length, sig.is_signed, int(sig.minimum),
                     int(sig.maximum)))
    return tuple(plan)


def _representable(n: int, signed: bool) -> tuple[int, int]:
    """The values an ``n``-bit field holds: two's complement when ``signed``."""
    return (-(1 << (n - 1)), (1 << (n - 1)) - 1) if signed else (0, (1 << n) - 1)


def exact(plan: tuple[PlanSignal, ...] | None, length: int) -> bool:
    """True when every value the codec's ``encode`` accepts decodes back to itself: distinct
    names, fields inside the message and not overlapping, each DBC range inside what its
    field holds (a value the field cannot hold would be masked on the wire)."""
    if plan is None or len({sig[0] for sig in plan}) != len(plan):
        return False
    used = 0
    for _name, start, n, signed, lo, hi in plan:
        bits = ((1 << n) - 1) << start
        rlo, rhi = _representable(n, signed)
        if start < 0 or start + n > 8 * length or used & bits or lo < rlo or hi > rhi:
            return False
        used |= bits
    return True


def summarize(db: Any, key: str = "") -> ProtocolSummary:
    """The summary of a cantools database (in its message order)."""
    out = []
    for m in db.messages:
        plan = bit_plan(m)
        out.append(MessageInfo(
            m.name, int(m.frame_id), int(m.length), bool(m.is_fd), bool(m.is_extended_frame),
            tuple(m.senders or ()),
            tuple(SignalInfo(s.name, int(s.start), int(s.length), bool(s.is_signed),
                             None if s.minimum is None else float(s.minimum),
                             None if s.maximum is None else float(s.maximum))
                  for s in m.signals),
            plan, exact(plan, int(m.length))))
    return ProtocolSummary(key, tuple(out))


def dbc_sources() -> list[tuple[str, str]]:
    """``(file name, text)`` of the protocol's DBC files in load order: ``hilgate.dbc``, then
    every rig's (:func:`hil.registry.rig_files`)."""
    core = importlib.resources.files("hil.protocol").joinpath("hilgate.dbc")
    return [("hilgate.dbc", core.read_text("utf-8")),
            *((name, res.read_text("utf-8")) for name, res in rig_files(".dbc"))]


@cache
def load_database() -> cantools.database.can.Database:
    """The protocol: ``hilgate.dbc`` (core frames) merged with the ``*.dbc`` of every rig (one
    file per frame family: ``rigs/cmg/cmg.dbc``, ``rigs/os4/os4.dbc``...), loaded once.

    :raises ProtocolError: two files define the same frame ID or name.
    """
    import cantools
    import cantools.database

    db = cantools.database.can.Database(strict=True)
    for name, text in dbc_sources():
        try:
            part = cantools.database.load_string(text, database_format="dbc", strict=True)
        except Exception as exc:  # cantools raises several unrelated types on a bad file
            raise ProtocolError(f"{name}: {exc}") from exc
        assert isinstance(part, cantools.database.can.Database)
        clash = {m.frame_id for m in part.messages} & {m.frame_id for m in db.messages} or \
            {m.name for m in part.messages} & {m.name for m in db.messages}
        if clash:
            raise ProtocolError(f"{name} redefines frames already defined: {sorted(clash)}")
        # what ``Database.add_dbc_string`` does, without parsing the text a second time
        db.messages.extend(part.messages)
        db.nodes[:] = part.nodes
        db.buses[:] = part.buses
        db.version = part.version
        db.dbc = part.dbc
    db.refresh()
    return db


def cache_folder() -> Path | None:
    """The cache folder, or None when it is off (``HILGATE_PROTOCOL_CACHE=off``)."""
    env = os.environ.get("HILGATE_PROTOCOL_CACHE")
    if env is not None:
        return None if env.strip().lower() in ("off", "0", "") else Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "hilgate" / "protocol"


def _key(sources: list[tuple[str, str]]) -> str:
    from importlib import metadata

    h = hashlib.sha256(f"hilgate protocol summary {FORMAT}\n".encode())
    try:
        h.update(f"cantools {metadata.version('cantools')}\n".encode())
    except metadata.PackageNotFoundError:
        h.update(b"cantools ?\n")
    here = Path(__file__).resolve().parent
    for mod in ("summary.py", "codec.py"):
        h.update((here / mod).read_bytes())
    for name, text in sources:
        h.update(f"\n{name}\n{len(text)}\n".encode())
        h.update(text.encode("utf-8"))
    return h.hexdigest()


def _to_json(s: ProtocolSummary) -> dict[str, Any]:
    return {"messages": [
        {"name": m.name, "frame_id": m.frame_id, "length": m.length, "is_fd": m.is_fd,
         "is_extended_frame": m.is_extended_frame, "senders": list(m.senders),
         "signals": [[g.name, g.start, g.length, g.is_signed, g.minimum, g.maximum]
                     for g in m.signals],
         "plan": None if m.plan is None else [list(p) for p in m.plan], "exact": m.exact}
        for m in s.messages]}


def _from_json(key: str, doc: dict[str, Any]) -> ProtocolSummary:
    msgs = []
    for m in doc["messages"]:
        plan = m["plan"]
        msgs.append(MessageInfo(
            str(m["name"]), int(m["frame_id"]), int(m["length"]), bool(m["is_fd"]),
            bool(m["is_extended_frame"]), tuple(str(x) for x in m["senders"]),
            tuple(SignalInfo(str(n), int(st), int(ln), bool(sg),
                             None if lo is None else float(lo), None if hi is None else float(hi))
                  for n, st, ln, sg, lo, hi in m["signals"]),
            None if plan is None else tuple((str(n), int(st), int(ln), bool(sg), int(lo), int(hi))
                                            for n, st, ln, sg, lo, hi in plan),
            bool(m["exact"])))
    return ProtocolSummary(key, tuple(msgs))


def _digest(payload: Any) -> str:
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def read_entry(path: Path, key: str) -> Any:
    """The payload of cache entry ``path`` when it carries ``key`` and its payload's digest;
    None when it is missing, torn or edited (the caller rebuilds it)."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        if doc.get("key") != key or doc.get("sha256") != _digest(doc["payload"]):
            return None
        return doc["payload"]
    except (OSError, ValueError, KeyError, TypeError, AttributeError):
        return None


def write_entry(path: Path, key: str, payload: Any) -> None:
    """Write cache entry ``path`` atomically (a folder that cannot be written: nothing)."""
    doc = {"key": key, "sha256": _digest(payload), "payload": payload}
    with contextlib.suppress(OSError):  # a read-only home: the parse every time, no error
        write_json_atomic(path, doc)  # (and a killed writer's temporary files swept)


@cache
def protocol_summary() -> ProtocolSummary:
    """The shipped protocol's summary (cached per process, and on disk: see the module doc).

    :raises ProtocolError: a DBC file does not parse, or two define the same frame.
    """
    sources = dbc_sources()
    key = _key(sources)
    folder = cache_folder()
    path = None if folder is None else folder / f"{key}.json"
    if path is not None and (found := read_entry(path, key)) is not None:
        with contextlib.suppress(ValueError, KeyError, TypeError):
            return _from_json(key, found)
    summary = summarize(load_database(), key)
    if path is not None:
        write_entry(path, key, _to_json(summary))
    return summary
