"""Who may be answered: the Host header policy (DNS rebinding), token redaction, exposure."""

from __future__ import annotations

import ipaddress
import re

from .config import LOOPBACK_NAMES, DashboardConfig, parse_host

_TOKEN_IN_TEXT = re.compile(r"(token=)[^&\s\"]*", re.IGNORECASE)


def redact(text: str) -> str:
    """``text`` with any ``token=…`` value replaced (request lines go to the log)."""
    return _TOKEN_IN_TEXT.sub(r"\1***", text)


def is_wildcard(host: str) -> bool:
    return host.strip("[]") in ("", "0.0.0.0", "::")


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


def _norm(name: str) -> str:
    """A host name as compared: an IP address in its canonical form, a name as it is."""
    try:
        return str(ipaddress.ip_address(name))
    except ValueError:
        return name


class HostPolicy:
    """Which ``Host`` headers the dashboard answers: the defence against DNS rebinding.

    A web page on another site can make the browser resolve its own name to 127.0.0.1 and
    read this server's answers as same-origin; the ``Host`` header still carries that name.
    Accepted: ``localhost``, ``127.0.0.1`` and ``[::1]`` with the dashboard's port, the bind
    address, and the configured ``allow_hosts`` (``NAME`` with the dashboard's port,
    ``NAME:PORT`` as given, ``*`` for any). With a wildcard bind address (``0.0.0.0``, ``::``)
    any IP address literal is accepted too: a rebinding page can only reach the server under a
    *name*, so an address in the Host header is what the user typed.

    Args:
        config: the dashboard's settings.
        port: the bound port.
    """

    def __init__(self, config: DashboardConfig, port: int) -> None:
        self.port = port
        self.any_host = "*" in config.allow_hosts
        self.any_ip = is_wildcard(config.host)
        names: list[tuple[str, int | None]] = [(n, None) for n in LOOPBACK_NAMES]
        if not self.any_ip:
            bind = config.host.strip("[]")
            names.append((bind.lower(), None) if _is_ip(bind) else parse_host(bind))
        names += [parse_host(h) for h in config.allow_hosts if h != "*"]
        self._names = {(_norm(n), p) for n, p in names}

    def allows(self, value: str) -> bool:
        """True when a request with ``Host: value`` may be answered."""
        if self.any_host:
            return True
        try:
            name, port = parse_host(value)
        except ValueError:
            return False
        name = _norm(name)
        for n, p in self._names:
            if n == name and self._port_ok(port, p):
                return True
        return self.any_ip and _is_ip(name) and self._port_ok(port, None)

    def _port_ok(self, got: int | None, entry: int | None) -> bool:
        if entry is None:  # the dashboard's own port (a Host without one means 80)
            return (got or 80) == self.port
        # An entry with a port (a proxy in front): without one the browser used 80 or 443.
        return got == entry or (got is None and entry in (80, 443))


def exposure_warning(config: DashboardConfig, port: int) -> str | None:
    """The warning for a dashboard reachable beyond this machine without a token, or None."""
    if not config.exposed or config.token is not None:
        return None
    return (
        f"listening on {config.host or '*'}:{port} without a token: anyone who can reach this "
        "port can watch the camera and the chair's state; set WHEELCHAIR_DASHBOARD_TOKEN, "
        "--token-file or --token (then open the page as http://HOST:PORT/#token=TOKEN)"
    )
