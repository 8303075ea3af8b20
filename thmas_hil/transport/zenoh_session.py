"""Every Zenoh session is opened here, with this place's rules applied whatever else is given:
listen endpoints on loopback unless the config names others, multicast scouting, gossip and
shared memory off, messages larger than :data:`MAX_MESSAGE_SIZE` dropped by the transport,
user/password authentication when credentials are given, and the session closed on exit (a
session left open with Python callbacks hangs the interpreter at exit)."""

import ipaddress
import json
import logging
import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import psutil
import zenoh

from thmas_hil.errors import ZenohError

log = logging.getLogger(__name__)

LOOPBACK_ANY_PORT = "tcp/127.0.0.1:0"
#: the largest message a session reassembles (Zenoh's default is 1 GiB): the apps' messages
#: are a few KB (telemetry of 512 modules 3 KB, its JSON form 20 KB), so a 10 MB payload
#: from a peer is dropped by the transport before it costs any memory
MAX_MESSAGE_SIZE = 256 * 1024


@dataclass(frozen=True)
class Credentials:
    """Who this session logs in as, and (for a listening session) the accounts it accepts."""

    user: str
    password: str
    dictionary_file: Path | None = None

    @classmethod
    def from_file(cls, path: Path, user: str) -> "Credentials":
        """Look ``user`` up in a ``user:password`` dictionary file."""
        try:
            lines = path.read_text().splitlines()
        except OSError as e:
            raise ZenohError(f"{path}: cannot read Zenoh credentials: {e.strerror}") from None
        for line in lines:
            name, sep, password = line.strip().partition(":")
            if sep and name == user:
                return cls(user, password, path)
        raise ZenohError(f"{path}: no account for Zenoh user {user!r}")

    def users(self) -> list[str]:
        """Every account in the dictionary file."""
        if self.dictionary_file is None:
            return [self.user]
        return [
            ln.split(":", 1)[0] for ln in self.dictionary_file.read_text().splitlines() if ":" in ln
        ]


@dataclass(frozen=True)
class SessionSpec:
    """How to open one session."""

    mode: str = "peer"
    listen: tuple[str, ...] = (LOOPBACK_ANY_PORT,)
    connect: tuple[str, ...] = ()
    config_file: Path | None = None
    credentials: Credentials | None = None
    #: the ``access_control`` block (a listening session's rules), if any
    access_control: dict[str, Any] | None = None
    #: network interfaces (by name) a listen endpoint may be on besides loopback
    interfaces: tuple[str, ...] = ()
    extra: dict[str, Any] = field(default_factory=dict)


#: Zenoh link protocols over IP (the only ones a session of this project listens on)
IP_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws"})


def _addresses(endpoint: str) -> list[ipaddress.IPv4Address | ipaddress.IPv6Address]:
    """The addresses a ``proto/host:port[?meta][#config]`` listen endpoint binds, resolved as
    the OS resolves them (``0`` and ``0x0`` are the unspecified IPv4 address, which the caller
    refuses; ``127.1`` is 127.0.0.1; an IPv4-mapped IPv6 address is its IPv4 address)."""
    proto, _, rest = endpoint.partition("/")
    if proto not in IP_PROTOCOLS:
        raise ZenohError(
            f"listen endpoint {endpoint!r}: only {', '.join(sorted(IP_PROTOCOLS))} endpoints "
            "are listened on"
        )
    address = rest.split("#", 1)[0].split("?", 1)[0]
    host, sep, port = address.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if not sep or not host or not port.isdigit() or int(port) > 0xFFFF:
        raise ZenohError(f"listen endpoint {endpoint!r}: expected {proto}/HOST:PORT")
    try:
        infos = socket.getaddrinfo(host, int(port), proto=socket.IPPROTO_TCP)
    except (OSError, UnicodeError) as e:
        raise ZenohError(f"listen endpoint {endpoint!r}: cannot resolve {host!r}: {e}") from None
    out = []
    for info in infos:
        ip = ipaddress.ip_address(str(info[4][0]).split("%", 1)[0])
        if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
            ip = ip.ipv4_mapped
        out.append(ip)
    return out


def interface_addresses(name: str) -> set[ipaddress.IPv4Address | ipaddress.IPv6Address]:
    """The IP addresses of network interface ``name`` (none when there is no such one)."""
    out = set()
    for a in psutil.net_if_addrs().get(name, []):
        if a.family in (socket.AF_INET, socket.AF_INET6):
            out.add(ipaddress.ip_address(a.address.split("%", 1)[0]))
    return out


def check_listen(endpoint: str, interfaces: tuple[str, ...] = ()) -> str | None:
    """Refuse (:class:`ZenohError`) a listen endpoint that would be reachable beyond this
    machine: every address it resolves to must be loopback (127.0.0.0/8, ::1), or an address
    of one of the ``interfaces`` a config names explicitly; then the warning to say is
    returned. The unspecified address (every interface) is always refused."""
    beyond = []
    for ip in _addresses(endpoint):
        if ip.is_loopback:
            continue
        if ip.is_unspecified:
            raise ZenohError(
                f"listen endpoint {endpoint}: {ip} is every interface; name one address "
                "(e.g. tcp/127.0.0.1:7447)"
            )
        named = [i for i in interfaces if ip in interface_addresses(i)]
        if not named:
            raise ZenohError(
                f"listen endpoint {endpoint}: {ip} is not loopback (127.0.0.0/8, ::1); to "
                "listen on a network, name its interface in zenoh.interfaces"
            )
        beyond.append(f"{ip} ({named[0]})")
    if not beyond:
        return None
    return f"Zenoh listens beyond loopback on {', '.join(beyond)} ({endpoint}), as configured"


def build_config(spec: SessionSpec) -> zenoh.Config:
    """The zenoh.Config for ``spec``: a user's JSON5 file first, then this place's rules on top
    (mode, listen and connect endpoints, scouting off, credentials, access control)."""
    try:
        conf = zenoh.Config.from_file(str(spec.config_file)) if spec.config_file else zenoh.Config()
        settings: dict[str, Any] = {
            "mode": spec.mode,
            "scouting/multicast/enabled": False,
            "scouting/gossip/enabled": False,
            "connect/endpoints": list(spec.connect),
            # a connect target that is not up yet is tried again soon (Zenoh's default backs
            # off to 4 s: a recorder started before a short run connected after its end)
            "connect/retry": {
                "period_init_ms": 100,
                "period_max_ms": 500,
                "period_increase_factor": 2,
            },
            "transport/link/rx/max_message_size": MAX_MESSAGE_SIZE,
            # off: with it on (Zenoh's default), a local peer's payloads over 3 KB travel in a
            # shared-memory pool that the size limit above never sees (a 10 MB command was
            # taken whole); the apps' messages are small, and /dev/shm is shared by every user
            "transport/shared_memory/enabled": False,
        }
        for endpoint in spec.listen:
            if (warning := check_listen(endpoint, spec.interfaces)) is not None:
                log.warning("%s", warning)
        settings["listen/endpoints"] = list(spec.listen)  # a config file's are replaced
        if spec.credentials is not None:
            settings["transport/auth/usrpwd/user"] = spec.credentials.user
            settings["transport/auth/usrpwd/password"] = spec.credentials.password
            if spec.credentials.dictionary_file is not None:
                settings["transport/auth/usrpwd/dictionary_file"] = str(
                    spec.credentials.dictionary_file
                )
        if spec.access_control is not None:
            settings["access_control"] = spec.access_control
        settings.update(spec.extra)
        for key, value in settings.items():
            conf.insert_json5(key, json.dumps(value))
    except zenoh.ZError as e:
        raise ZenohError(f"Zenoh config: {e}") from None
    return conf


@contextmanager
def open_session(spec: SessionSpec) -> Iterator[zenoh.Session]:
    """An open session, closed when the block ends (also on errors)."""
    try:
        session = zenoh.open(build_config(spec))
    except zenoh.ZError as e:
        raise ZenohError(
            f"cannot open Zenoh session ({spec.mode}, listen {list(spec.listen)}, "
            f"connect {list(spec.connect)}): {e}"
        ) from None
    try:
        yield session
    finally:
        session.close()  # type: ignore[no-untyped-call]


def credentials_for(
    user: str, dictionary: str | None, *, accounts_only: bool = False
) -> Credentials | None:
    """This process's Zenoh login: THMAS_ZENOH_USER / THMAS_ZENOH_PASSWORD, or ``user`` looked
    up in the dictionary file (``dictionary`` or THMAS_ZENOH_CREDENTIALS); ``None`` when no
    credentials are configured at all (then there is no authentication)."""
    path = os.environ.get("THMAS_ZENOH_CREDENTIALS") or dictionary
    name = os.environ.get("THMAS_ZENOH_USER", user)
    password = os.environ.get("THMAS_ZENOH_PASSWORD")
    if path is None:
        if password is not None:
            raise ZenohError(
                "THMAS_ZENOH_PASSWORD is set but no credentials file names the accounts "
                "(zenoh.credentials or THMAS_ZENOH_CREDENTIALS): a listening session could "
                "check nobody, so nobody could connect; give the user:password file"
            )
        return None
    if password is not None:
        return Credentials(name, password, Path(path))
    if accounts_only:  # a router checks the accounts; it logs in nowhere itself
        return Credentials(name, "", Path(path))
    return Credentials.from_file(Path(path), name)


def matched(publisher: zenoh.Publisher) -> bool:
    """Whether some subscriber receives ``publisher``'s samples now. (The ``MatchingStatus``
    object itself is always true; its ``matching`` field is the answer, which the package's
    type stubs do not know.)"""
    status: Any = publisher.matching_status
    return bool(status.matching)
