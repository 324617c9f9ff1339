"""MAVLink 2 message signing (both sides: swarmctl's links and the built-in emulator).

A signed MAVLink 2 packet has the incompatibility flag 0x01 set and 13 more bytes after the CRC: the
link id (1 byte), a 48-bit timestamp (little endian, 10 µs units since 2015-01-01 00:00 UTC) and the
first 6 bytes of SHA-256(secret key + header + payload + CRC + link id + timestamp). The CRC covers the
header with the flag set. A receiver keeps the last timestamp of every (link id, system, component)
stream and rejects a packet whose timestamp is not newer (a replay); a stream it has not seen yet must
not be more than a minute older than the newest timestamp it knows (pymavlink's and PX4's rule).

Keys are 32 bytes. Nothing here ever prints, logs or returns a key: :class:`SigningConfig` hides it in
its ``repr``, errors name where a key came from, never the key.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import re
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

EPOCH_2015_S = 1420070400
"""Unix time of 2015-01-01 00:00 UTC, the origin of signing timestamps."""
KEY_LEN = 32
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01
NEW_STREAM_WINDOW = 60 * 100_000
"""A stream seen for the first time may be at most 60 s (in 10 µs units) older than the newest timestamp."""
KEY_ENV = "SWARMCTL_SIGNING_KEY"
"""The variable through which ``swarmctl fly`` hands the key to its emulator child (never the command line)."""

OK, UNSIGNED, BAD_SIGNATURE, REPLAY = 0, 1, 2, 3
REASONS = {UNSIGNED: "unsigned", BAD_SIGNATURE: "bad signature", REPLAY: "replayed or stale timestamp"}

_HEX_KEY = re.compile(r"[0-9a-fA-F]{64}")
_ENV_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _crc16() -> Callable[[Any], int]:
    try:
        from fastcrc import crc16  # pymavlink's own (optional) dependency

        return crc16.mcrf4xx  # type: ignore[no-any-return]
    except ImportError:  # pragma: no cover - pymavlink falls back the same way
        from pymavlink.generator.mavcrc import x25crc_slow

        return lambda data: int(x25crc_slow(bytes(data)).crc)


def now_timestamp(wall_clock: Callable[[], float] = time.time) -> int:
    """The current signing timestamp (10 µs units since 2015-01-01)."""
    return max(0, int((wall_clock() - EPOCH_2015_S) * 100_000))


def parse_key(text: str) -> bytes | None:
    """32 bytes from 64 hex digits (surrounding whitespace allowed), else None."""
    text = text.strip()
    return bytes.fromhex(text) if _HEX_KEY.fullmatch(text) else None


def key_problem(value: object) -> str | None:
    """Why ``value`` is not a valid inline key (never quoting it), or None."""
    if not isinstance(value, str):
        return "must be a quoted string of 64 hex digits (32 bytes)"
    if parse_key(value) is None:
        return f"must be 64 hex digits (32 bytes), got {len(value.strip())} characters"
    return None


def env_name_problem(value: object) -> str | None:
    if not isinstance(value, str) or not _ENV_NAME.fullmatch(value):
        return "must be an environment variable name (letters, digits, _)"
    return None


def read_key_file(path: Path) -> bytes:
    """A key file: 64 hex digits (a text line) or exactly 32 raw bytes. Raises ValueError without the key."""
    data = path.read_bytes()
    if len(data) == KEY_LEN and parse_key(data.decode("latin-1")) is None:
        return data
    try:
        key = parse_key(data.decode("ascii"))
    except UnicodeDecodeError:
        key = None
    if key is None:
        raise ValueError(f"{path}: must hold 64 hex digits or 32 raw bytes ({len(data)} bytes found)")
    return key


def read_key_env(name: str, environ: Mapping[str, str] | None = None) -> bytes:
    env = os.environ if environ is None else environ
    if name not in env:
        raise ValueError(f"environment variable {name} is not set")
    key = parse_key(env[name])
    if key is None:
        raise ValueError(f"environment variable {name} must hold 64 hex digits (32 bytes)")
    return key


@dataclass(frozen=True)
class SigningConfig:
    """A secret key and whether unsigned traffic is refused. The key never shows in ``repr``/``str``."""

    key: bytes = field(repr=False)
    require: bool = False
    link_id: int = 0

    def __post_init__(self) -> None:
        if len(self.key) != KEY_LEN:
            raise ValueError(f"a signing key has {KEY_LEN} bytes, got {len(self.key)}")
        if not 0 <= self.link_id <= 255:
            raise ValueError("link_id must be 0..255")

    def __repr__(self) -> str:
        return f"SigningConfig(key=<hidden>, require={self.require}, link_id={self.link_id})"

    __str__ = __repr__


class Signer:
    """Signs outgoing MAVLink 2 packets with one key; timestamps increase strictly from packet to packet."""

    __slots__ = ("_clock", "_crc", "_key", "link_id", "timestamp")

    def __init__(self, key: bytes, link_id: int = 0, wall_clock: Callable[[], float] = time.time) -> None:
        if len(key) != KEY_LEN:
            raise ValueError(f"a signing key has {KEY_LEN} bytes, got {len(key)}")
        self._key = key
        self.link_id = link_id
        self._clock = wall_clock
        self._crc = _crc16()
        self.timestamp = now_timestamp(wall_clock)

    def __repr__(self) -> str:
        return f"Signer(link_id={self.link_id}, timestamp={self.timestamp})"

    def _next_timestamp(self) -> int:
        ts = now_timestamp(self._clock)
        if ts <= self.timestamp:
            ts = self.timestamp + 1
        self.timestamp = ts
        return ts

    def signature(self, frame: bytes, link_id: int | None = None) -> bytes:
        """The 13 signature bytes of ``frame`` (a complete packet with the signed flag already set, up to
        and including its CRC)."""
        tail = bytes((self.link_id if link_id is None else link_id,)) + self._next_timestamp().to_bytes(6, "little")
        return tail + hashlib.sha256(self._key + frame + tail).digest()[:6]

    def sign(self, packet: bytes, crc_extra: int, link_id: int | None = None) -> bytes:
        """``packet`` (an unsigned MAVLink 2 packet) signed: flag set, CRC recomputed, signature appended.
        MAVLink 1 and already signed packets are returned as they are."""
        if packet[0] != 0xFD or packet[2] & IFLAG_SIGNED:
            return packet
        head = bytearray(packet[:-2])
        head[2] |= IFLAG_SIGNED
        crc = self._crc(bytes(head[1:]) + bytes((crc_extra,)))
        frame = bytes(head) + crc.to_bytes(2, "little")
        return frame + self.signature(frame, link_id)


class Verifier:
    """Checks incoming MAVLink 2 packets against one key and rejects replays, per (link id, sysid, compid)."""

    __slots__ = ("_key", "_streams", "timestamp")

    def __init__(self, key: bytes, wall_clock: Callable[[], float] = time.time) -> None:
        if len(key) != KEY_LEN:
            raise ValueError(f"a signing key has {KEY_LEN} bytes, got {len(key)}")
        self._key = key
        self._streams: dict[tuple[int, int, int], int] = {}
        self.timestamp = now_timestamp(wall_clock)
        """The newest timestamp known (own clock at start, then the newest valid packet's)."""

    def __repr__(self) -> str:
        return f"Verifier(streams={len(self._streams)})"

    def check(self, data: bytes, start: int, end: int) -> int:
        """OK, UNSIGNED, BAD_SIGNATURE or REPLAY for the packet ``data[start:end]`` (CRC already checked;
        ``end`` includes the signature of a signed packet). A valid packet advances its stream."""
        if data[start] != 0xFD or not data[start + 2] & IFLAG_SIGNED or end - start < 12 + SIGNATURE_LEN:
            return UNSIGNED
        sig_at = end - 6
        digest = hashlib.sha256(self._key + data[start:sig_at]).digest()[:6]
        if not hmac.compare_digest(digest, data[sig_at:end]):
            return BAD_SIGNATURE
        ts = int.from_bytes(data[end - 12 : sig_at], "little")
        stream = (data[end - 13], data[start + 5], data[start + 6])
        last = self._streams.get(stream)
        if last is not None:
            if ts <= last:
                return REPLAY
        elif ts + NEW_STREAM_WINDOW < self.timestamp:
            return REPLAY
        self._streams[stream] = ts
        if ts > self.timestamp:
            self.timestamp = ts
        return OK


def crc_extras(dialect: Any) -> dict[int, int]:
    """{msgid: CRC extra} of a generated pymavlink dialect module."""
    return {int(msgid): int(cls.crc_extra) for msgid, cls in dialect.mavlink_map.items()}


def mission_signing(
    security: Any, mission_path: Path | None, environ: Mapping[str, str] | None = None
) -> SigningConfig | None:
    """The signing setup of a mission's ``security`` section (None: no key), reading a key file (relative to
    the mission file's directory) or an environment variable. Raises ConfigError naming the key, never the key."""
    from ..errors import ConfigError

    source = None if mission_path is None else str(mission_path)
    try:
        if security.signing_key is not None:
            key = parse_key(security.signing_key)
            assert key is not None  # validated by the schema
        elif security.signing_key_file is not None:
            path = Path(security.signing_key_file).expanduser()
            if not path.is_absolute() and mission_path is not None:
                path = mission_path.parent / path
            try:
                key = read_key_file(path)
            except OSError as exc:
                raise ValueError(f"cannot read {path}: {exc.strerror or exc}") from None
        elif security.signing_key_env is not None:
            key = read_key_env(security.signing_key_env, environ)
        elif security.require_signing:
            key = None
        else:
            return None
    except ValueError as exc:
        what = "security.signing_key_file" if security.signing_key_file is not None else "security.signing_key_env"
        raise ConfigError(str(exc), source=source, key=what) from None
    if key is None:
        raise ConfigError(
            "needs a key: signing_key, signing_key_file or signing_key_env (a run directory's mission.yaml "
            "never holds an inline key)",
            source=source,
            key="security.require_signing",
        )
    return SigningConfig(key, require=bool(security.require_signing))
