"""A rig's own DBC: the protocol expanded to the node IDs of one scenario (no I/O).

The shipped DBC files define each message once, at its base ID (node 0); on the wire a frame's
ID is ``base | node``. Stock tools (cantools, SavvyCAN, CANalyzer, canmatrix) match IDs
exactly, so they cannot read a log with the shipped files unless told to mask the node bits
(``cantools decode -m 0x7f0``). :func:`rig_database` writes one message per (message, node)
instead, named ``NAME`` for node 0 (the simulation master) and ``NAME_N<id>`` for node ``id``,
with the node's firmware in the message comment; a message whose ``HilNodeAddressed``
attribute is 0 (the lockstep clock, SIM_*) exists at node 0 only. Value tables (``VAL_``),
units and comments come from the shipped files; a message whose ``HilPerTick`` attribute is 1
is sent once per tick and gets ``GenMsgCycleTime`` = the scenario's tick period (ms).
"""

from __future__ import annotations

import copy
import hashlib
import json
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.errors import ProtocolError

from .codec import MAX_NODE, NODE_MASK, load_database
from .summary import cache_folder, protocol_summary, read_entry, write_entry

if TYPE_CHECKING:
    import cantools.database

__all__ = ["cached_rig_dbc_text", "node_message_name", "rig_database", "rig_dbc_text"]

_PER_TICK = "HilPerTick"
_ADDRESSED = "HilNodeAddressed"


def node_message_name(name: str, node: int) -> str:
    """The expanded DBC name of message ``name`` for ``node`` (``NAME`` or ``NAME_N<node>``)."""
    return name if node == 0 else f"{name}_N{node}"


def _attribute(msg: Any, name: str) -> Any:
    dbc = msg.dbc
    if dbc is None or name not in dbc.attributes:
        return None
    return dbc.attributes[name].value


def rig_database(nodes: Mapping[int, str], *, period_ms: float | None = None,
                 base: cantools.database.can.Database | None = None
                 ) -> cantools.database.can.Database:
    """The protocol with one message per node of the rig.

    :param nodes: node ID (1..15) -> firmware name (for the comments).
    :param period_ms: the tick period, ms; the cycle time of per-tick messages (``HilPerTick``).
    :param base: the protocol database (the shipped, merged one by default).
    :raises ProtocolError: a node ID outside 1..15.
    """
    for node in nodes:
        if not 1 <= node <= MAX_NODE:
            raise ProtocolError(f"node id must be 1..{MAX_NODE}, got {node}")
    src = base if base is not None else load_database()
    out = copy.deepcopy(src)
    out.messages.clear()
    out.version = "hilgate rig"
    if out.dbc is not None:  # merged files: every attribute a message carries gets its BA_DEF_
        for msg in src.messages:
            for name, attr in (msg.dbc.attributes.items() if msg.dbc is not None else ()):
                out.dbc.attribute_definitions.setdefault(name, attr.definition)
    for msg in src.messages:
        addressed = _attribute(msg, _ADDRESSED) != 0
        for node in [0, *sorted(nodes)] if addressed else [0]:
            m = copy.deepcopy(msg)
            m.frame_id = (msg.frame_id & ~NODE_MASK) | node
            m.name = node_message_name(msg.name, node)
            who = "simulation master / broadcast" if node == 0 else f"node {node}: {nodes[node]}"
            text = msg.comment or ""
            m.comment = f"{text} [{who}]".strip()
            if _attribute(msg, _PER_TICK) == 1 and period_ms is not None:
                m.cycle_time = max(1, round(period_ms))  # cantools writes GenMsgCycleTime
            out.messages.append(m)
    out.refresh()
    return out


def rig_dbc_text(nodes: Mapping[int, str], *, period_ms: float | None = None) -> str:
    """:func:`rig_database` as DBC text (what ``rig.dbc`` of a run directory holds)."""
    text: str = rig_database(nodes, period_ms=period_ms).as_dbc_string()
    return text


def cached_rig_dbc_text(nodes: Mapping[int, str], *, period_ms: float | None = None) -> str:
    """:func:`rig_dbc_text`, from a checked cache entry when one exists (the protocol cache of
    :mod:`hil.protocol.summary`): the text is a function of the protocol's sources (the
    summary's key), this module's source, the nodes and the period, and cantools' import and
    expansion cost 0.3 s of CPU per ``hil run`` (2-vCPU AMD EPYC, 2026-12-17)."""
    folder = cache_folder()
    if folder is None:
        return rig_dbc_text(nodes, period_ms=period_ms)
    h = hashlib.sha256(b"hilgate rig.dbc 1\n")
    h.update(protocol_summary().key.encode())
    h.update(Path(__file__).resolve().read_bytes())
    h.update(json.dumps([sorted((int(k), str(v)) for k, v in nodes.items()),
                         None if period_ms is None else repr(float(period_ms))]).encode())
    key = h.hexdigest()
    path = folder / f"rigdbc-{key}.json"
    text = read_entry(path, key)
    if isinstance(text, str):
        return text
    text = rig_dbc_text(nodes, period_ms=period_ms)
    write_entry(path, key, text)
    return text
