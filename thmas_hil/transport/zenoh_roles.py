"""The Zenoh session each app opens, from the system config: who it logs in as, where it
listens and connects, and what each account may do (deny by default, allow per role).

Roles and what the listening sessions (gateways, the router) let them do, for one system:

==========  ==========================================================================
supervisor  put / delete on ``.../gw/*/cmd``; its token ``.../supervisor/alive``; subscribe
            to and query the gateways' keys; receives telemetry, events, acks, status
recorder    subscribe to and query the gateways' keys; its token ``.../recorder/alive``;
            receives telemetry, events, acks, status
gateway     put its telemetry, events and acks; answer status; its token ``.../gw/*/alive``
==========  ==========================================================================

Anything else from anyone (a put on ``**`` or ``thmas/<system>/**``, a supervisor token
declared by the recorder, forged telemetry from the supervisor's account) is denied; the
gateway also takes a command only when its key is literally its own command key.
"""

from pathlib import Path
from typing import Any

from thmas_hil.config import Config
from thmas_hil.errors import ConfigError
from thmas_hil.link.keys import SystemKeys
from thmas_hil.transport.zenoh_session import Credentials, SessionSpec, credentials_for

SUPERVISOR_USER = "supervisor"
RECORDER_USER = "recorder"
GATEWAY_USER = "gateway"
#: the router's own login (it needs none: it only checks the others)
ROUTER_USER = "router"
ROLES = (SUPERVISOR_USER, GATEWAY_USER, RECORDER_USER)


def _rule(rid: str, flow: str, messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {
        "id": rid,
        "permission": "allow",
        "flows": [flow],
        "messages": messages,
        "key_exprs": keys,
    }


#: the rules of :func:`rules` each role is granted
GRANTS = {
    SUPERVISOR_USER: ["command-subscriber", "watch", "ask-status", "hear", "hear-status",
                      "hear-tokens", "command", "supervisor-token"],
    RECORDER_USER: ["watch", "ask-status", "hear", "hear-status", "hear-tokens",
                    "recorder-token"],
    GATEWAY_USER: ["watch", "ask-status", "hear", "hear-status", "hear-tokens", "publish",
                   "answer-status", "gateway-token", "take-commands", "declare-status",
                   "learn-interest"],
}  # fmt: skip


def rules(system: str) -> list[dict[str, Any]]:
    """Every allow rule of ``system``'s access control, by id (:data:`GRANTS` says whose)."""
    k = SystemKeys(system)
    out_keys = k.all_published
    everything = [k.everything]
    watch = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
    return [
        _rule("watch", "ingress", watch, everything),
        _rule("ask-status", "ingress", ["query"], [k.all_status]),
        _rule("hear", "egress", ["put", "delete"], out_keys),
        _rule("hear-status", "egress", ["reply", "declare_queryable"], [k.all_status]),
        _rule("hear-tokens", "egress", ["liveliness_token"], everything),
        _rule("command", "ingress", ["put", "delete"], [k.all_commands]),
        # the gateway's command subscriber must be declared to the supervisor, or its puts
        # would never be sent
        _rule("command-subscriber", "egress", ["declare_subscriber"], [k.all_commands]),
        _rule("supervisor-token", "ingress", ["liveliness_token"], [k.supervisor_alive]),
        _rule("recorder-token", "ingress", ["liveliness_token"], [k.recorder_alive]),
        _rule("publish", "ingress", ["put", "delete"], out_keys),
        _rule("answer-status", "ingress", ["reply"], [k.all_status]),
        _rule("gateway-token", "ingress", ["liveliness_token"], [k.gateways_alive]),
        _rule("take-commands", "egress", ["put", "delete"], [k.all_commands]),
        # through a router, a gateway also declares its status queryable there and learns the
        # others' interest (subscribers, liveliness, status queries) from it
        _rule("declare-status", "ingress", ["declare_queryable"], [k.all_status]),
        _rule(
            "learn-interest",
            "egress",
            ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "query"],
            everything,
        ),
    ]


def role_acl(system: str, creds: Credentials) -> dict[str, Any]:
    """Access control for a listening session of ``system``: deny by default; each role may
    do what it needs and nothing more (see the module's table)."""
    users = set(creds.users())
    roles = [role for role in ROLES if role in users]
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules(system),
        "subjects": [{"id": role, "usernames": [role]} for role in roles],
        "policies": [
            {"id": f"{role}-role", "rules": GRANTS[role], "subjects": [role]} for role in roles
        ],
    }


def router_spec(cfg: Config) -> SessionSpec:
    """``thmas-hil router``: a Zenoh session in router mode on ``zenoh.router`` that checks
    every account's password and applies the roles' access control to everything it routes."""
    z = cfg.zenoh
    if z.router is None:
        raise ConfigError("zenoh.router: no router endpoint is configured")
    creds = credentials_for(ROUTER_USER, z.credentials, accounts_only=True)
    return SessionSpec(
        mode="router",
        listen=(z.router,),
        connect=tuple(z.connect),
        config_file=Path(z.config_file) if z.config_file else None,
        credentials=creds,
        access_control=role_acl(cfg.system.name, creds) if creds is not None else None,
        interfaces=tuple(z.interfaces),
    )


def gateway_names(cfg: Config) -> list[str]:
    """The system's gateways: one per arm of a three-phase config, else ``zenoh.gateways``'s."""
    return [arm.name for arm in cfg.arms] or sorted(cfg.zenoh.gateways)


def _endpoint(cfg: Config, name: str) -> str:
    """Where gateway ``name`` listens (peer-to-peer, no router)."""
    z = cfg.zenoh
    if name not in gateway_names(cfg):
        raise ConfigError(f"no gateway {name!r}: the system has {', '.join(gateway_names(cfg))}")
    if name not in z.gateways:
        raise ConfigError(
            f"zenoh.gateways has no endpoint for gateway {name!r}; give one, or a zenoh.router "
            "they all connect to"
        )
    return z.gateways[name]


def gateway_spec(cfg: Config, name: str) -> SessionSpec:
    """A gateway's session: it listens on its endpoint from ``zenoh.gateways`` (or, with a
    ``zenoh.router``, connects to the router as a client, which then applies the access
    control)."""
    z = cfg.zenoh
    if name not in gateway_names(cfg):
        raise ConfigError(f"no gateway {name!r}: the system has {', '.join(gateway_names(cfg))}")
    creds = credentials_for(GATEWAY_USER, z.credentials)
    if z.router is not None:
        return SessionSpec(
            mode="client",
            listen=(),
            connect=(z.router, *z.connect),
            config_file=Path(z.config_file) if z.config_file else None,
            credentials=creds,
        )
    acl = None
    if creds is not None and creds.dictionary_file is not None:
        acl = role_acl(cfg.system.name, creds)
    return SessionSpec(
        listen=(_endpoint(cfg, name),),
        connect=tuple(z.connect),
        config_file=Path(z.config_file) if z.config_file else None,
        credentials=creds,
        access_control=acl,
        interfaces=tuple(z.interfaces),
    )


def client_spec(cfg: Config, user: str, gateways: list[str] | None = None) -> SessionSpec:
    """A supervisor's or recorder's session: it connects to the gateways (and routers)."""
    z = cfg.zenoh
    names = gateways if gateways is not None else gateway_names(cfg)
    missing = [g for g in names if g not in gateway_names(cfg)]
    if missing:
        raise ConfigError(
            f"no gateway {missing[0]!r}: the system has {', '.join(gateway_names(cfg))}"
        )
    via = [z.router] if z.router is not None else [_endpoint(cfg, g) for g in names]
    return SessionSpec(
        mode="client" if z.router is not None else "peer",
        listen=(),
        connect=tuple(via + z.connect),
        config_file=Path(z.config_file) if z.config_file else None,
        credentials=credentials_for(user, z.credentials),
    )
