"""The Zenoh session each app opens, from the system config: who it logs in as, where it
listens and connects, and (for gateways) that only the supervisor may command."""

from pathlib import Path

from thmas_hil.config import Config
from thmas_hil.errors import ConfigError
from thmas_hil.protocol.keys import SystemKeys
from thmas_hil.transport.zenoh_session import (
    SessionSpec,
    commands_only_from,
    credentials_for,
)

SUPERVISOR_USER = "supervisor"


def gateway_spec(cfg: Config, name: str) -> SessionSpec:
    """A gateway's session: it listens on its endpoint from ``zenoh.gateways``."""
    z = cfg.zenoh
    if name not in z.gateways:
        raise ConfigError(f"zenoh.gateways has no gateway {name!r} (it has {sorted(z.gateways)})")
    creds = credentials_for("gateway", z.credentials)
    acl = None
    if creds is not None and creds.dictionary_file is not None:
        acl = commands_only_from(SUPERVISOR_USER, creds, SystemKeys(cfg.system.name).all_commands)
    return SessionSpec(
        listen=(z.gateways[name],),
        connect=tuple(z.connect),
        config_file=Path(z.config_file) if z.config_file else None,
        credentials=creds,
        access_control=acl,
    )


def client_spec(cfg: Config, user: str, gateways: list[str] | None = None) -> SessionSpec:
    """A supervisor's or recorder's session: it connects to the gateways (and routers)."""
    z = cfg.zenoh
    names = gateways if gateways is not None else sorted(z.gateways)
    missing = [g for g in names if g not in z.gateways]
    if missing:
        raise ConfigError(f"zenoh.gateways has no gateway {missing[0]!r}")
    return SessionSpec(
        listen=(),
        connect=tuple([z.gateways[g] for g in names] + z.connect),
        config_file=Path(z.config_file) if z.config_file else None,
        credentials=credentials_for(user, z.credentials),
    )
