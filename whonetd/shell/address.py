"""``HOST:PORT`` as the config writes it (``[gnss] gpsd``, ``[output] tcp``), parsed once.

Errors are ValueError with the reason only; the caller names where the text came from (the
config file and key, or the component that was handed it).
"""

from __future__ import annotations

import ipaddress
from typing import Final

GPSD_PORT: Final = 2947


def host_port(text: str, *, default_port: int | None = None, min_port: int = 1) -> tuple[str, int]:
    """``host:port``, ``[v6]:port`` or (with ``default_port``) a bare host -> (host, port)."""
    host, port_text = text, ""
    if text.startswith("["):
        end = text.find("]")
        rest = text[end + 1 :] if end > 0 else "?"
        if rest != "" and not rest.startswith(":"):
            raise ValueError("expected HOST:PORT or [IPV6]:PORT")
        host, port_text = text[1:end], rest[1:]
    elif text.count(":") == 1:
        host, port_text = text.split(":")
    if host == "":
        raise ValueError("no host")
    if port_text == "":
        if default_port is None:
            raise ValueError("expected HOST:PORT or [IPV6]:PORT, e.g. 127.0.0.1:2948")
        return host, default_port
    if not port_text.isdigit() or not min_port <= int(port_text) <= 65535:
        raise ValueError(f"port must be {min_port}..65535, got {port_text!r}")
    return host, int(port_text)


def gpsd_address(text: str) -> tuple[str, int]:
    """A gpsd to connect to: ``host[:port]``, gpsd's port 2947 by default."""
    return host_port(text, default_port=GPSD_PORT)


def loopback_address(text: str) -> tuple[str, int]:
    """An address to serve on: a loopback IP (the protocol has no authentication), port 0 = any."""
    host, port = host_port(text, min_port=0)
    if host == "localhost":
        host = "127.0.0.1"
    try:
        address = ipaddress.ip_address(host)
    except ValueError:
        raise ValueError(f"{host!r} is not an IP address") from None
    if not address.is_loopback:
        raise ValueError("only loopback addresses are allowed (the protocol has no authentication)")
    return host, port
