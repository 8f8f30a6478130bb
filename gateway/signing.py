"""MAVLink 2 message signing for one link: keys, the allow-unsigned policy, replay protection.

The key is 32 bytes: from a file (32 raw bytes, or 64 hex digits) or from a passphrase as
MAVProxy's ``signing setup`` and DroneCAN's mavcan derive it (SHA-256 of the ASCII text).

Replay protection follows the MAVLink 2 signing spec: a stream ``(link_id, system, component)``
must carry strictly increasing timestamps (10 µs units since 2015-01-01). pymavlink's
``MAVLink.check_signature`` stores a stream's timestamp *before* it checks the signature, so a
forged packet with a timestamp far in the future would lock the genuine sender out. The
:class:`SignatureGuard` here checks the signature first and advances the stream timestamp only
for a packet whose signature is correct.

The signing timestamp is wall-clock based because the protocol defines it so; it is not used
for any timing inside the gateway.
"""

from __future__ import annotations

import hashlib
import hmac
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hil.errors import ConfigError

__all__ = ["SignatureGuard", "SigningConfig", "SigningStats", "key_from_passphrase", "load_key"]

_EPOCH_2015 = 1420070400
_TS = struct.Struct("<IH")
RADIO_STATUS = 109


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte key for ``passphrase`` (SHA-256 of its ASCII bytes, as MAVProxy does)."""
    return hashlib.sha256(passphrase.encode("ascii")).digest()


def load_key(path: Path) -> bytes:
    """Read a key file: 32 raw bytes or 64 hex digits (whitespace around them ignored).

    :raises ConfigError: the file holds neither.
    """
    data = path.read_bytes()
    if len(data) == 32:
        return data
    text = data.strip()
    if len(text) == 64:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError) as exc:
            raise ConfigError(f"{path}: signing key is not 64 hex digits") from exc
    raise ConfigError(f"{path}: a signing key file holds 32 bytes or 64 hex digits, "
                      f"got {len(data)} bytes")


def signing_timestamp_now() -> int:
    """The current MAVLink signing timestamp (10 µs units since 2015-01-01 UTC)."""
    return int((time.time() - _EPOCH_2015) * 100_000)


@dataclass(frozen=True)
class SigningConfig:
    """Signing of one link.

    :param key: the 32-byte secret key.
    :param link_id: the link ID put in outgoing signatures (0..255).
    :param sign_outgoing: sign what the gateway sends on this link.
    :param allow_unsigned: message IDs accepted without a (valid) signature; by default only
        RADIO_STATUS (109), which radios inject unsigned.
    """

    key: bytes
    link_id: int = 0
    sign_outgoing: bool = True
    allow_unsigned: frozenset[int] = frozenset({RADIO_STATUS})

    def __post_init__(self) -> None:
        if len(self.key) != 32:
            raise ConfigError(f"a MAVLink signing key is 32 bytes, got {len(self.key)}")
        if not 0 <= self.link_id <= 255:
            raise ConfigError(f"signing link_id must be 0..255, got {self.link_id}")


@dataclass
class SigningStats:
    """Counters of one link's signature checks (packets)."""

    good: int = 0
    unsigned_accepted: int = 0
    unsigned_rejected: int = 0
    forged: int = 0
    replayed: int = 0
    last_rejected: list[int] = field(default_factory=list)  # msg IDs of the last 16 rejects

    @property
    def rejected(self) -> int:
        """Every packet refused for its signature (unsigned, forged, replayed)."""
        return self.unsigned_rejected + self.forged + self.replayed


class SignatureGuard:
    """Installs signing on one pymavlink ``MAVLink`` parser/encoder and checks it safely.

    :param mav: the link's ``MAVLink`` object (its ``signing`` state is set up here).
    :param config: the key and policy.
    :param streams: the last timestamp of each stream ``(link_id, system, component)``; pass
        the same dict to the guards of every link with the same key, so a packet captured on
        one link can't be replayed on another.
    """

    def __init__(self, mav: Any, config: SigningConfig,
                 streams: dict[tuple[int, int, int], int] | None = None) -> None:
        self.config = config
        self.stats = SigningStats()
        self._streams: dict[tuple[int, int, int], int] = streams if streams is not None else {}
        self._failure: str | None = None
        s = mav.signing
        s.secret_key = config.key
        s.link_id = config.link_id
        s.sign_outgoing = config.sign_outgoing
        s.timestamp = signing_timestamp_now()
        s.allow_unsigned_callback = self._allow_unsigned
        self._signing = s
        # pymavlink calls self.check_signature(msgbuf, sys, comp): replace it for this instance
        mav.check_signature = self.check_signature

    def check_signature(self, msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        """Signature first, then the stream timestamp; only a good packet advances it."""
        expected = hashlib.sha256(self.config.key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(expected, bytes(msgbuf[-6:])):
            self._failure = "forged"
            return False
        link_id = msgbuf[-13]
        tlow, thigh = _TS.unpack(bytes(msgbuf[-12:-6]))
        timestamp = tlow + (thigh << 32)
        key = (link_id, src_system, src_component)
        last = self._streams.get(key)
        if last is not None and timestamp <= last:
            self._failure = "replayed"
            return False
        if last is None and timestamp + 6_000_000 < self._signing.timestamp:
            self._failure = "replayed"  # a new stream more than a minute old
            return False
        self._streams[key] = timestamp
        self._signing.stream_timestamps[key] = timestamp
        self._signing.timestamp = max(self._signing.timestamp, timestamp)
        self.stats.good += 1
        return True

    def _allow_unsigned(self, mav: Any, msg_id: int) -> bool:
        failure, self._failure = self._failure, None
        if msg_id in self.config.allow_unsigned:
            self.stats.unsigned_accepted += 1
            return True
        if failure == "forged":
            self.stats.forged += 1
        elif failure == "replayed":
            self.stats.replayed += 1
        else:
            self.stats.unsigned_rejected += 1
        self.stats.last_rejected = [*self.stats.last_rejected[-15:], msg_id]
        return False
