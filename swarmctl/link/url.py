"""Connection URLs of vehicle links: ``udpin:HOST:PORT``, ``udpout:HOST:PORT``, ``tcp:HOST:PORT`` and
``serial:DEVICE[:BAUD]``.

MAVSDK spellings (``udpin://HOST:PORT``, ``udp://`` = udpin, ``serial:///dev/ttyACM0:921600``) and bare
serial devices (``/dev/ttyUSB0``) are accepted too, so a URL copied from ``swarmctl sitl`` or a MAVSDK
script works as is.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

LinkKind = Literal["udpin", "udpout", "tcp", "serial"]

DEFAULT_BAUD = 57600
"""Telemetry radio default (SiK); USB links to PX4 ignore the rate."""

_ALIASES: dict[str, LinkKind] = {
    "udpin": "udpin",
    "udp": "udpin",
    "udpout": "udpout",
    "tcp": "tcp",
    "serial": "serial",
}


@dataclass(frozen=True, slots=True)
class LinkUrl:
    """A parsed link URL; for ``serial`` ``host`` is the device and ``port`` the baud rate."""

    kind: LinkKind
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


def _port(text: str, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise ValueError(f"{what} must be a number, got {text!r}") from None
    if not 1 <= value <= (65535 if what == "port" else 10_000_000):
        raise ValueError(f"{what} out of range: {value}")
    return value


def parse_url(text: str) -> LinkUrl:
    """Parse a link URL; raises ValueError with a one-line reason."""
    raw = text.strip()
    if raw.startswith("/dev/") or raw.upper().startswith("COM"):
        raw = "serial:" + raw
    scheme, sep, rest = raw.partition(":")
    if not sep or scheme.lower() not in _ALIASES:
        raise ValueError(
            f"unknown link URL {text!r} (expected udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT "
            "or serial:DEVICE[:BAUD])"
        )
    kind = _ALIASES[scheme.lower()]
    if rest.startswith("//"):
        rest = rest[2:]
    if kind == "serial":
        device, _, baud = rest.rpartition(":") if rest.rpartition(":")[2].isdigit() else (rest, "", "")
        if not device:
            raise ValueError(f"serial URL {text!r} names no device")
        return LinkUrl("serial", device, _port(baud, "baud rate") if baud else DEFAULT_BAUD)
    host, sep, port = rest.rpartition(":")
    if kind == "udpin" and sep and not host:
        host = "0.0.0.0"  # MAVSDK's udp://:14540 listens on every interface
    if not sep or not host:
        raise ValueError(f"{kind} URL {text!r} must be {kind}:HOST:PORT")
    return LinkUrl(kind, host, _port(port, "port"))
