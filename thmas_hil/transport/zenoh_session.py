"""Every Zenoh session is opened here, with this place's rules applied whatever else is given:
listen endpoints on loopback unless the config names others, multicast scouting and gossip off,
user/password authentication when credentials are given, and the session closed on exit (a
session left open with Python callbacks hangs the interpreter at exit)."""

import ipaddress
import json
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from thmas_hil.errors import ZenohError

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
    extra: dict[str, Any] = field(default_factory=dict)


def _every_interface(endpoint: str) -> bool:
    """Whether a ``proto/host:port`` endpoint names the unspecified address (all interfaces)."""
    host = endpoint.partition("/")[2].rpartition(":")[0].strip("[]")
    try:
        return ipaddress.ip_address(host).is_unspecified
    except ValueError:
        return False  # a host name: resolved by Zenoh to one address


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
            "transport/link/rx/max_message_size": MAX_MESSAGE_SIZE,
        }
        for endpoint in spec.listen:
            if _every_interface(endpoint):
                raise ZenohError(
                    f"listen endpoint {endpoint}: name one interface's address "
                    "(e.g. tcp/127.0.0.1:7447), not every interface"
                )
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
