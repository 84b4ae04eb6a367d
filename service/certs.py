"""``perception certs``: a CA, per-node TLS keys and certificates, per-node Zenoh configs."""

from __future__ import annotations

import argparse
import datetime as dt
import ipaddress
import logging
import os
import re
import secrets
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from importlib.resources import files
from pathlib import Path

from wheelchair_perception.plumbing.cliopts import CommandParser, common_parser
from wheelchair_perception.plumbing.logs import setup_logging

log = logging.getLogger(__name__)

ZENOH_DIR = Path(str(files("wheelchair_perception.deploy") / "zenoh"))
ROUTER_TEMPLATE = ZENOH_DIR / "lan-secure.json5"
CLIENT_TEMPLATE = ZENOH_DIR / "lan-secure-client.json5"

ROUTER = "router"
# The nodes of the secure topology; their names are the certificates' common names, which the
# router's access-control policy (lan-secure.json5) knows as subjects.
DEFAULT_NODES: tuple[str, ...] = (
    ROUTER,
    "capture",
    "perception",
    "controller",
    "joystick",
    "base",
    "dashboard",
)
DEFAULT_DAYS = 825
CA_DAYS = 3650
# schemas.keys.DEFAULT_ROBOT, repeated: this module must not import the schemas package (it
# needs pydantic), so that the installer can run it with the system Python (a test checks).
DEFAULT_ROBOT = "jiaolong"
# The CA's common name; a robot-bound CA is "wheelchair-ca-<robot>".
CA_NAME = "wheelchair-ca"
DEFAULT_ROUTER_ENDPOINT = "tls/localhost:7447"
DEFAULT_LISTEN_ENDPOINT = "tls/0.0.0.0:7447"
# The router's certificate also names the local host, so that loopback endpoints verify.
LOCAL_SANS: tuple[str, ...] = ("localhost", "127.0.0.1", "::1")

_NODE = re.compile(r"^[a-z][a-z0-9-]{0,62}$")
# A robot id is one key-expression chunk (schemas.keys): no '/', '*', '$', '?', quotes.
_ROBOT = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


class CertError(RuntimeError):
    """A certificate could not be made (openssl missing or failing, a bad name)."""


@dataclass(frozen=True)
class NodeFiles:
    """The files of one node in a certificate directory."""

    name: str
    cert: Path
    key: Path
    config: Path


def _openssl() -> str:
    exe = shutil.which("openssl")
    if exe is None:
        raise CertError("the openssl command is not installed (Debian: apt-get install openssl)")
    return exe


def _run(args: Sequence[str]) -> str:
    # umask 077: every file openssl creates (keys included) is private from its first byte.
    proc = subprocess.run(
        [_openssl(), *args], capture_output=True, text=True, umask=0o077, check=False, timeout=60
    )
    if proc.returncode != 0:
        raise CertError(f"openssl {args[0]} failed: {proc.stderr.strip()[-800:]}")
    return proc.stdout


def _san_entry(name: str) -> str:
    try:
        return f"IP:{ipaddress.ip_address(name)}"
    except ValueError:
        pass
    if not re.match(r"^[A-Za-z0-9*]([A-Za-z0-9.-]{0,252})$", name):
        raise CertError(f"subject alternative name {name!r}: not a host name nor an IP")
    return f"DNS:{name}"


def check_node_name(name: str) -> str:
    """A node name is a certificate CN and an ACL subject: lowercase letters, digits, '-'."""
    if not _NODE.match(name):
        raise CertError(
            f"node name {name!r}: use lowercase letters, digits and '-' "
            "(it becomes the certificate's common name)"
        )
    return name


def check_robot(robot: str) -> str:
    """A robot id goes into every ACL key expression: one key chunk (letters, digits, _ - .)."""
    if not _ROBOT.match(robot):
        raise CertError(
            f"robot id {robot!r}: use 1-64 letters, digits, '_', '-' or '.' "
            "(it becomes a key-expression chunk of every access rule)"
        )
    return robot


def ca_name(robot: str) -> str:
    """The common name of the CA of ``robot``'s certificates."""
    return f"{CA_NAME}-{check_robot(robot)}"


def subject_cn(cert: Path) -> str:
    """The common name of a certificate's subject."""
    out = _run(["x509", "-in", str(cert), "-noout", "-subject", "-nameopt", "multiline"])
    for line in out.splitlines():
        key, sep, value = line.strip().partition("=")
        if sep and key.strip() == "commonName":
            return value.strip()
    raise CertError(f"{cert}: no common name in its subject")


def ca_robot(out_dir: Path) -> str | None:
    """The robot the CA of ``out_dir`` was made for (None: a CA made before CAs named one)."""
    cn = subject_cn(out_dir / "ca.pem")
    if cn == CA_NAME:
        return None
    if not cn.startswith(CA_NAME + "-"):
        raise CertError(f"{out_dir / 'ca.pem'}: CN {cn!r} is not a wheelchair CA")
    return cn[len(CA_NAME) + 1 :]


def make_ca(out_dir: Path, *, days: int = CA_DAYS, name: str = CA_NAME) -> None:
    """Create ``ca.key`` (0600) and the self-signed ``ca.pem`` (EC P-256) in ``out_dir``."""
    _run(
        [
            "req",
            "-x509",
            "-new",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:prime256v1",
            "-nodes",
            "-keyout",
            str(out_dir / "ca.key"),
            "-out",
            str(out_dir / "ca.pem"),
            "-days",
            str(days),
            "-sha256",
            "-subj",
            f"/CN={name}",
            "-addext",
            "basicConstraints=critical,CA:TRUE,pathlen:0",
            "-addext",
            "keyUsage=critical,keyCertSign,cRLSign",
            "-addext",
            "subjectKeyIdentifier=hash",
        ]
    )
    os.chmod(out_dir / "ca.key", 0o600)
    os.chmod(out_dir / "ca.pem", 0o644)
    log.info("event=ca_created dir=%s days=%d", out_dir, days)


def issue(
    out_dir: Path,
    node: str,
    *,
    days: int = DEFAULT_DAYS,
    sans: Sequence[str] = (),
    server: bool = False,
) -> tuple[Path, Path]:
    """Issue ``<node>.key`` (0600) and ``<node>.pem`` signed by the CA in ``out_dir``.

    The certificate's CN and first SAN are the node name. The router's certificate is valid
    for TLS server and client authentication and also names ``localhost``, ``127.0.0.1``,
    ``::1`` and ``sans`` (the hosts clients connect to); every other node's certificate is
    for client authentication only, so that a node's stolen key cannot pose as the router.

    Args:
        out_dir: the certificate directory (holds ``ca.pem`` and ``ca.key``).
        node: node name (CN).
        days: validity, days.
        sans: extra host names / IPs (the router's).
        server: also valid as a TLS server (implied for the router).

    Returns:
        (certificate path, key path).
    """
    check_node_name(node)
    key, cert = out_dir / f"{node}.key", out_dir / f"{node}.pem"
    server = node == ROUTER or server
    names = list(dict.fromkeys([node, *(LOCAL_SANS if server else ()), *sans]))
    ext = (
        "\n".join(
            [
                "basicConstraints=critical,CA:FALSE",
                "keyUsage=critical,digitalSignature",
                "extendedKeyUsage=" + ("serverAuth,clientAuth" if server else "clientAuth"),
                "subjectKeyIdentifier=hash",
                "authorityKeyIdentifier=keyid",
                "subjectAltName=" + ",".join(_san_entry(n) for n in names),
            ]
        )
        + "\n"
    )
    _run(["genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", str(key)])
    os.chmod(key, 0o600)
    with tempfile.TemporaryDirectory(prefix="certs-") as tmp:
        csr, extfile = Path(tmp) / "node.csr", Path(tmp) / "ext.cnf"
        extfile.write_text(ext)
        _run(["req", "-new", "-key", str(key), "-subj", f"/CN={node}", "-out", str(csr)])
        _run(
            [
                "x509",
                "-req",
                "-in",
                str(csr),
                "-CA",
                str(out_dir / "ca.pem"),
                "-CAkey",
                str(out_dir / "ca.key"),
                "-set_serial",
                f"0x{secrets.randbits(120):x}",
                "-days",
                str(days),
                "-sha256",
                "-extfile",
                str(extfile),
                "-out",
                str(cert),
            ]
        )
    os.chmod(cert, 0o644)
    log.info("event=cert_issued node=%s days=%d sans=%s", node, days, ",".join(names))
    return cert, key


def render_config(
    template: Path,
    *,
    certs_dir: Path,
    node: str,
    router: str,
    listen: str,
    robot: str = DEFAULT_ROBOT,
) -> str:
    """A node's Zenoh config: the template with the placeholders filled in.

    ``@ROBOT@`` (the router's access rules: ``wheelchair/<robot>/…``) must be a valid robot id.
    """
    text = template.read_text()
    for placeholder, value in (
        ("@CERTS@", str(certs_dir.resolve())),
        ("@NODE@", node),
        ("@ROUTER@", router),
        ("@LISTEN@", listen),
        ("@ROBOT@", check_robot(robot)),
    ):
        if '"' in value or "\\" in value:
            raise CertError(f"{placeholder} value {value!r} must not contain quotes or '\\'")
        text = text.replace(placeholder, value)
    left = re.search(r"@[A-Z]+@", text)
    if left:
        raise CertError(f"{template}: unknown placeholder {left.group(0)}")
    return text


def write_configs(
    out_dir: Path,
    nodes: Sequence[str],
    *,
    router: str = DEFAULT_ROUTER_ENDPOINT,
    listen: str = DEFAULT_LISTEN_ENDPOINT,
    templates: Path = ZENOH_DIR,
    robot: str = DEFAULT_ROBOT,
) -> list[Path]:
    """Write ``zenoh-<node>.json5`` for each node (the router's from its own template).

    Args:
        out_dir: the certificate directory (the configs reference its files).
        nodes: node names.
        router: the router endpoint in the clients' configs.
        listen: the router's listen endpoint.
        templates: directory of ``lan-secure.json5`` and ``lan-secure-client.json5``.
        robot: the robot id the router's access rules are bound to.

    Returns:
        The paths written.
    """
    router_t, client_t = templates / ROUTER_TEMPLATE.name, templates / CLIENT_TEMPLATE.name
    for t in (router_t, client_t):
        if not t.is_file():
            raise CertError(
                f"template {t} not found (pass --templates DIR: the checkout's deploy/zenoh)"
            )
    written = []
    for node in nodes:
        template = router_t if node == ROUTER else client_t
        path = out_dir / f"zenoh-{node}.json5"
        path.write_text(
            render_config(
                template, certs_dir=out_dir, node=node, router=router, listen=listen, robot=robot
            )
        )
        os.chmod(path, 0o644)
        written.append(path)
    return written


def not_after(cert: Path) -> dt.datetime:
    """The expiry of a certificate (UTC)."""
    out = _run(["x509", "-in", str(cert), "-noout", "-enddate"]).strip()
    stamp = out.split("=", 1)[1]
    return dt.datetime.strptime(stamp, "%b %d %H:%M:%S %Y %Z").replace(tzinfo=dt.timezone.utc)


def init(
    out_dir: Path,
    nodes: Sequence[str] = DEFAULT_NODES,
    *,
    days: int = DEFAULT_DAYS,
    router_sans: Sequence[str] = (),
    router: str = DEFAULT_ROUTER_ENDPOINT,
    listen: str = DEFAULT_LISTEN_ENDPOINT,
    force: bool = False,
    templates: Path = ZENOH_DIR,
    robot: str = DEFAULT_ROBOT,
) -> list[NodeFiles]:
    """Make (or complete) a certificate directory: CA, node keys and certificates, configs.

    Idempotent: an existing CA is kept and an existing node certificate is not re-issued
    unless ``force``; the configs are always rewritten from the templates.

    One directory, one CA, one robot: the CA's name says which robot it is for
    (``wheelchair-ca-<robot>``) and the router's access rules name that robot's keys only, so
    a certificate of this CA acts for this robot only. Completing a directory for another robot
    is refused (its certificates would then be trusted for both): make a new directory.

    Args:
        out_dir: the directory (created 0700).
        nodes: node names; ``router`` is always added.
        days: validity of the node certificates, days.
        router_sans: extra host names / IPs of the router's certificate (how LAN clients reach
            it, e.g. the laptop's address).
        router: the router endpoint written in the clients' configs.
        listen: the endpoint written in the router's config.
        force: re-issue the node certificates (the CA is never replaced; delete it to do so).
        templates: directory of the Zenoh config templates.
        robot: the robot id the CA is made for and the router's access rules name.

    Returns:
        The files of each node.
    """
    if days <= 0:
        raise CertError(f"--days {days}: must be positive")
    check_robot(robot)
    names = list(dict.fromkeys([ROUTER, *(check_node_name(n) for n in nodes)]))
    out_dir.mkdir(parents=True, exist_ok=True)
    os.chmod(out_dir, 0o700)
    if not (out_dir / "ca.pem").exists() or not (out_dir / "ca.key").exists():
        if any((out_dir / f"{n}.pem").exists() for n in names):
            raise CertError(
                f"{out_dir}: node certificates without a CA; remove them or restore "
                "ca.pem and ca.key"
            )
        make_ca(out_dir, name=ca_name(robot))
    else:
        owner = ca_robot(out_dir)
        if owner is None:
            # A CA from before CAs named their robot: kept (re-keying is the operator's call),
            # and the rules are still bound to `robot`.
            log.warning(
                "event=ca_not_robot_bound dir=%s robot=%s hint=re-key the CA to bind it "
                "(see deploy/README.md, revocation)",
                out_dir,
                robot,
            )
        elif owner != robot:
            raise CertError(
                f"{out_dir} holds the CA of robot {owner!r}, not {robot!r}: one CA per robot "
                "(its certificates would act for both); use another directory, or re-key: "
                "move this one away and run init again"
            )
    files = []
    for node in names:
        cert, key = out_dir / f"{node}.pem", out_dir / f"{node}.key"
        if force or not cert.exists() or not key.exists():
            issue(out_dir, node, days=days, sans=router_sans if node == ROUTER else ())
        else:
            log.info("event=cert_kept node=%s not_after=%s", node, not_after(cert).isoformat())
        files.append(NodeFiles(node, cert, key, out_dir / f"zenoh-{node}.json5"))
    write_configs(out_dir, names, router=router, listen=listen, templates=templates, robot=robot)
    log.info("event=certs_ready dir=%s robot=%s nodes=%s", out_dir, robot, ",".join(names))
    return files


def _split(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def build_parser() -> argparse.ArgumentParser:
    """Options of ``perception certs``."""
    ap = CommandParser(prog="perception certs", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True, metavar="ACTION")
    p = sub.add_parser(
        "init",
        help="make or complete a certificate directory",
        description=init.__doc__.split("\n")[0] if init.__doc__ else None,
        parents=[common_parser(daemon=False, zenoh=False)],
    )
    p.add_argument("dir", type=Path, help="certificate directory (e.g. /etc/wheelchair/certs)")
    p.add_argument(
        "--nodes",
        type=_split,
        default=list(DEFAULT_NODES),
        help=f"comma-separated node names (default {','.join(DEFAULT_NODES)}); "
        "'router' is always added",
    )
    p.add_argument(
        "--days",
        type=int,
        default=DEFAULT_DAYS,
        help=f"node certificate validity, days (default {DEFAULT_DAYS})",
    )
    p.add_argument(
        "--router-san",
        type=_split,
        default=[],
        help="extra comma-separated host names / IPs of the router's certificate",
    )
    p.add_argument(
        "--router",
        default=DEFAULT_ROUTER_ENDPOINT,
        help="router endpoint in the clients' configs",
    )
    p.add_argument(
        "--listen",
        default=DEFAULT_LISTEN_ENDPOINT,
        help="router listen endpoint",
    )
    p.add_argument(
        "--robot",
        default=DEFAULT_ROBOT,
        help=f"robot id the CA is made for and the router's access rules are bound to "
        f"(wheelchair/<robot>/…; default {DEFAULT_ROBOT})",
    )
    p.add_argument("--force", action="store_true", help="re-issue existing node certificates")
    p.add_argument(
        "--templates",
        type=Path,
        default=ZENOH_DIR,
        help=f"directory of the Zenoh config templates (default {ZENOH_DIR})",
    )
    s = sub.add_parser(
        "show",
        help="list the certificates of a directory and their expiry",
        parents=[common_parser(daemon=False, zenoh=False)],
    )
    s.add_argument("dir", type=Path, help="certificate directory")
    return ap


def main(argv: list[str] | None = None) -> int:
    """``perception certs init DIR [--nodes …] [--days N]`` | ``perception certs show DIR``."""
    args = build_parser().parse_args(argv)
    setup_logging(args.log_level)
    try:
        if args.command == "init":
            files = init(
                args.dir,
                args.nodes,
                days=args.days,
                router_sans=args.router_san,
                router=args.router,
                listen=args.listen,
                force=args.force,
                templates=args.templates,
                robot=args.robot,
            )
            print(
                f"certificates of robot {args.robot} in {args.dir.resolve()} "
                "(keep ca.key offline once issued):"
            )
            for f in files:
                print(f"  {f.name:<12} {f.cert.name}  {f.key.name}  {f.config.name}")
            return 0
        certs = sorted(p for p in args.dir.glob("*.pem"))
        if not certs:
            print(f"perception certs: error: no certificates in {args.dir}", file=sys.stderr)
            return 1
        if (args.dir / "ca.pem").exists():
            print(f"robot: {ca_robot(args.dir) or '(CA not bound to a robot: re-key it)'}")
        for cert in certs:
            print(f"{cert.name:<20} not after {not_after(cert).isoformat()}")
        return 0
    except CertError as exc:
        print(f"perception certs: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
