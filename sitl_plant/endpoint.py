"""The SITL's connection strings: ``udpin:HOST:PORT`` (listen, learn clients) and ``udpout:HOST:PORT``."""

from __future__ import annotations

from dataclasses import dataclass

from vtol_companion.errors import ConfigError


@dataclass(frozen=True)
class Endpoint:
    """``udpin`` binds host:port and learns clients; ``udpout`` also pushes to host:port from the start."""

    mode: str
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.mode}:{self.host}:{self.port}"


def parse_endpoint(url: str) -> Endpoint:
    """Parse ``udpin:HOST:PORT`` / ``udpout:HOST:PORT`` (``udp:`` = udpin; ``://`` also accepted)."""
    text = url.strip()
    scheme, sep, rest = text.partition(":")
    if not sep:
        raise ConfigError(f"--listen {url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    rest = rest.removeprefix("//")
    scheme = {"udp": "udpin"}.get(scheme, scheme)
    if scheme not in ("udpin", "udpout"):
        raise ConfigError(f"--listen {url!r}: scheme {scheme!r} is not supported (use udpin: or udpout:)")
    host, sep, port_s = rest.rpartition(":")
    if not sep or not host:
        raise ConfigError(f"--listen {url!r}: expected {scheme}:HOST:PORT")
    try:
        port = int(port_s)
    except ValueError:
        raise ConfigError(f"--listen {url!r}: port {port_s!r} is not an integer") from None
    if not 0 <= port <= 65535 or (scheme == "udpout" and port == 0):
        raise ConfigError(f"--listen {url!r}: port {port} is out of range")
    return Endpoint(scheme, host, port)
