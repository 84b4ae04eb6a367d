"""DashboardConfig: every setting of the dashboard, validated at start."""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SecretStr,
    ValidationError,
    field_validator,
)
from wheelchair_perception.schemas import keys
from wheelchair_perception.schemas.wire import DEFAULT_FUTURE_TOLERANCE_S

from .errors import ConfigError

TOKEN_ENV = "WHEELCHAIR_DASHBOARD_TOKEN"
"""Environment variable that may hold the access token (kept out of ``ps`` and unit files)."""

MIN_TOKEN_CHARS = 16
"""A shorter token could be guessed over the LAN: refused at start."""

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
"""Host header names always accepted: the page opened on this machine."""


class DashboardConfig(BaseModel):
    """Settings of ``perception dashboard``; loadable from a JSON file, overridable by flags."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    host: str = Field(default="127.0.0.1", description="HTTP bind address.")
    port: int = Field(default=8080, ge=0, le=65535, description="HTTP port (0 = any free one).")
    robot: str = Field(default=keys.DEFAULT_ROBOT, description="Robot id of the key expressions.")
    update_hz: float = Field(
        default=20.0, gt=0, le=60, description="State pushes per second to each page."
    )
    history_len: int = Field(
        default=300, ge=10, le=10_000, description="Metric points kept per component."
    )
    max_components: int = Field(
        default=32, ge=1, le=1024, description="Components tracked at most (liveliness/metrics)."
    )
    max_stages: int = Field(default=16, ge=1, le=64, description="Stage names kept per component.")
    max_clients: int = Field(
        default=8, ge=1, le=256, description="Concurrent event streams (open pages), all hosts."
    )
    max_clients_per_host: int = Field(
        default=4, ge=1, le=256, description="Concurrent event streams from one client address."
    )
    max_connections: int = Field(
        default=16,
        ge=1,
        le=1024,
        description="Connections served at once for pages, API and images (event streams have "
        "their own limit, so open pages never lock requests out); more are answered 503.",
    )
    max_connections_per_host: int = Field(
        default=8, ge=1, le=1024, description="Of those, from one client address at most."
    )
    header_timeout_s: float = Field(
        default=10.0,
        gt=0,
        le=300,
        description="Seconds a connection may take to send a request's line and headers, in "
        "total (however slowly it trickles them), and may stay idle between requests.",
    )
    write_timeout_s: float = Field(
        default=10.0,
        gt=0,
        le=300,
        description="Seconds one response or event write may block before the connection is "
        "dropped (a page that stopped reading).",
    )
    allow_hosts: tuple[str, ...] = Field(
        default=(),
        description="Host header names accepted besides localhost, 127.0.0.1, [::1] and the "
        "bind address (each NAME or NAME:PORT; '*' accepts any, which turns off the "
        "DNS-rebinding protection).",
    )
    token: SecretStr | None = Field(
        default=None,
        description="Access token of the API and event stream (Authorization: Bearer, or "
        "?token=); None: no authentication.",
    )
    token_file: Path | None = Field(
        default=None, description="File holding the access token (first line; 0600 advised)."
    )
    future_tolerance_s: float = Field(
        default=DEFAULT_FUTURE_TOLERANCE_S,
        ge=0,
        le=3600,
        description="Messages stamped more than this ahead of this host's clock are refused "
        "and counted as bad input, seconds.",
    )
    bad_input_log_interval_s: float = Field(
        default=10.0, gt=0, description="At most one log line per kind of bad input per this, s."
    )
    jpeg_quality: int = Field(default=80, ge=10, le=100, description="JPEG quality, 10..100.")
    depth_max_m: float = Field(
        default=6.0, gt=0, le=20, description="Depth at the far end of the colour map, metres."
    )
    metrics_fresh_s: float = Field(
        default=3.0, gt=0, description="Metrics younger than this count as fresh, seconds."
    )
    metrics_dead_s: float = Field(
        default=10.0, gt=0, description="Metrics older than this mean the component is gone, s."
    )
    aliases: dict[str, str] = Field(
        default_factory=lambda: {"serve": "perception"},
        description="Liveliness token name -> metrics component name, where they differ.",
    )
    enroll_model: Path | None = Field(
        default=None,
        description="Model folder that enrolment from the page writes (on confirm, by a "
        "temporary folder and a rename) and adds its class to: the serve's watched --model "
        "folder on this machine. None: enrolment is off. It needs a token too.",
    )
    enroll_rate_hz: float = Field(
        default=10.0, gt=0, le=30, description="Frames a second kept while recording a pass."
    )
    enroll_max_seconds: float = Field(
        default=30.0, gt=0, le=120, description="Longest pass the page may ask for, seconds."
    )
    enroll_timeout_s: float = Field(
        default=300.0, gt=0, le=3600, description="`perception enroll` is stopped after this, s."
    )
    enroll_reload: bool = Field(
        default=True,
        description="After confirming, also ask the service to reload on its control key "
        "(…/perception/control/reload) and show its reply.",
    )
    enroll_reload_timeout_s: float = Field(
        default=60.0,
        gt=0,
        le=600,
        description="Seconds to wait for the service's reload reply (a swap loads the model "
        "in fresh processes first: about 13 s on a loaded 2-core machine).",
    )

    @field_validator("robot")
    @classmethod
    def _robot(cls, v: str) -> str:
        keys.robot_prefix(v)  # raises ValueError naming the bad id
        return v

    @field_validator("allow_hosts")
    @classmethod
    def _allow_hosts(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        for entry in v:
            if entry != "*":
                parse_host(entry)  # raises ValueError naming the bad entry
        return v

    @field_validator("enroll_model")
    @classmethod
    def _enroll_model(cls, v: Path | None) -> Path | None:
        if v is None:
            return v
        v = v.expanduser().absolute()
        if v.exists() and not v.is_dir():
            raise ValueError(f"{v} is not a folder")
        if not v.parent.is_dir():
            raise ValueError(f"{v.parent} (the model folder's parent) does not exist")
        return v

    @property
    def frame_interval_s(self) -> float:
        """Seconds between two state pushes."""
        return 1.0 / self.update_hz

    @property
    def exposed(self) -> bool:
        """True when the bind address is reachable from beyond this machine.

        Only a literal loopback address or ``localhost`` counts as private; a wildcard
        (``0.0.0.0``, ``::``, empty) or any other name or address is exposed.
        """
        if self.host.lower().rstrip(".") == "localhost":
            return False
        try:
            return not ipaddress.ip_address(self.host.strip("[]")).is_loopback
        except ValueError:
            return True

    @classmethod
    def load(
        cls,
        path: Path | None = None,
        *,
        token: str | None = None,
        token_file: Path | None = None,
        **overrides: object,
    ) -> DashboardConfig:
        """A config from a JSON file (or the defaults), then the given overrides.

        The token is resolved here, in this order: ``token``, ``token_file``, the file's
        ``token``, the file's ``token_file``. It never appears in an error message.

        Raises:
            ConfigError: the file is missing, a value is invalid, or the token file cannot be
                read or holds a token shorter than `MIN_TOKEN_CHARS`.
        """
        data: dict[str, object] = {}
        if path is not None:
            if not path.exists():
                raise ConfigError(f"dashboard config {path} does not exist")
            try:
                data = cls.model_validate_json(path.read_text()).model_dump()
            except ValidationError as exc:
                raise ConfigError(f"dashboard config {path}: {_one_line(exc)}") from None
        data.update({k: v for k, v in overrides.items() if v is not None})
        if token is not None or token_file is not None:
            # A token given on the command line replaces whatever the file named.
            data.pop("token", None)
            data["token_file"] = token_file
        try:
            config = cls.model_validate(data)
        except ValidationError as exc:
            raise ConfigError(f"dashboard config: {_one_line(exc)}") from None
        secret: str | None = token
        if secret is None and config.token is not None:
            secret = config.token.get_secret_value()
        if secret is None and config.token_file is not None:
            secret = read_token_file(config.token_file)
        if secret is None:
            return config
        if len(secret) < MIN_TOKEN_CHARS:
            raise ConfigError(
                f"the dashboard token is shorter than {MIN_TOKEN_CHARS} characters: "
                "make one with `openssl rand -hex 16`"
            )
        return config.model_copy(update={"token": SecretStr(secret)})


def read_token_file(path: Path) -> str:
    """The token in ``path``: its first line, surrounding whitespace removed.

    Raises:
        ConfigError: the file cannot be read or its first line is empty.
    """
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"token file {path}: cannot read it ({exc})") from None
    lines = text.splitlines()
    secret = lines[0].strip() if lines else ""
    if not secret:
        raise ConfigError(f"token file {path}: its first line is empty")
    return secret


def token_from_env() -> str | None:
    """The token in `TOKEN_ENV`, or None when unset or empty."""
    return os.environ.get(TOKEN_ENV) or None


def parse_host(value: str) -> tuple[str, int | None]:
    """A Host header (or allow-list entry) as (lower-case name, port or None).

    ``name``, ``name:port``, ``[v6]``, ``[v6]:port``; a trailing dot of the name is dropped.

    Raises:
        ValueError: the value is not of that form.
    """
    v = value.strip()
    port_text: str | None = None
    if v.startswith("["):
        name, sep, rest = v[1:].partition("]")
        if not sep or (rest and not rest.startswith(":")):
            raise ValueError(f"host {value!r}: expected [ADDRESS] or [ADDRESS]:PORT")
        port_text = rest[1:] if rest else None
    elif v.count(":") == 1:
        name, _, port_text = v.partition(":")
    elif ":" in v:
        raise ValueError(f"host {value!r}: an IPv6 address needs brackets, [ADDRESS]:PORT")
    else:
        name = v
    name = name.lower().rstrip(".")
    if not name or any(c.isspace() or c in "/@?#" for c in name):
        raise ValueError(f"host {value!r}: not a host name")
    port: int | None = None
    if port_text is not None:
        if not port_text.isdigit() or not 0 < int(port_text) < 65536:
            raise ValueError(f"host {value!r}: the port must be 1..65535")
        port = int(port_text)
    return name, port


def _one_line(exc: ValidationError) -> str:
    # Field and problem only: pydantic's own text spans lines and echoes the input values.
    return "; ".join(
        f"{'.'.join(str(p) for p in e['loc']) or 'value'}: {e['msg']}" for e in exc.errors()
    )
