"""The Zenoh configuration of a secure run, generated from the roles: mutual TLS and access control.

Every process of a secure run — router, world, herders, the CLI — runs the same ``access_control`` block
(Zenoh 1.x schema: ``rules`` / ``subjects`` keyed on ``cert_common_names`` / ``policies``), so a message is
checked where it *enters* each process, whichever way it came (peers of a run also talk directly, not only
through the router). What each role may send in (``ingress``) follows
:data:`cic_swarm.transport.keys.PUBLISHERS`:

========== ================================================================================================
role       may publish (``put``) — and declare
========== ================================================================================================
world      ``world/**``, ``herder/*/meas``, ``ctl/start`` (``--autostart``), ``ctl/stop`` (its end); the
           ``world/scenario`` queryable and its replies; its liveliness token ``alive/world``
herder-i   ``herder/i/info``, ``herder/i/cmd``, ``herder/i/status``; the query of ``world/scenario``; its
           token ``alive/herder/i``
operator   ``ctl/start``, ``ctl/stop`` (the CLI); subscribes to everything
monitor    nothing; subscribes to everything (``list``, ``echo``, ``hz``)
router     anything (it forwards the others' messages; it is trusted to check them at its own ingress)
========== ================================================================================================

Each role subscribes only to what it needs (a herder: ``world/tick``, ``world/roster``, its own ``meas``,
every ``info``, ``ctl/*`` and the liveliness roster). Everything may go out (``egress``) to every member: members only receive what they
subscribed to. Default: deny — a certificate of no role, or none at all, gets nothing through (and without a
certificate of the run's authority, no TLS link is made in the first place).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any, Final

from cic_swarm.security.certs import Identity, roles
from cic_swarm.transport.keys import Keys

__all__ = ["MESSAGES", "access_control", "tls_settings", "zenoh_json5", "zenoh_settings"]

MESSAGES: Final = (
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "reply",
    "declare_queryable",
    "liveliness_token",
    "liveliness_query",
    "declare_liveliness_subscriber",
)
"""Every message kind Zenoh's access control filters (1.x)."""

Rule = dict[str, Any]


def _keys(run: str | None) -> Keys:
    return Keys(run) if run is not None else Keys.every_run()


def _rule(rule_id: str, messages: Sequence[str], key_exprs: Sequence[str], flow: str = "ingress") -> Rule:
    return {
        "id": rule_id,
        "messages": list(messages),
        "flows": [flow],
        "permission": "allow",
        "key_exprs": sorted(set(key_exprs)),
    }


def _roster(k: Keys) -> list[Rule]:
    return [
        _rule("roster", ["declare_liveliness_subscriber", "liveliness_query"], [k.alive_all, k.monitor_all])
    ]


def _role_rules(role: str, k: Keys) -> list[Rule]:
    """The ingress rules of one role (see the module docstring)."""
    if role == "world":
        puts = [k.world_all, k.herders("meas"), k.ctl_start, k.ctl_stop]
        subs = [k.herders("cmd"), k.herders("status"), k.herders("info"), k.ctl_all]
        return [
            _rule("world-put", ["put"], puts),
            _rule("world-serve", ["declare_queryable", "reply"], [k.world_scenario]),
            _rule("world-sub", ["declare_subscriber"], subs),
            _rule("world-token", ["liveliness_token"], [k.alive_world]),
        ]
    if role.startswith("herder-"):
        i = int(role.split("-")[1])
        own = [k.herder_info(i), k.herder_cmd(i), k.herder_status(i)]
        subs = [k.world_tick, k.world_roster, k.herder_meas(i), k.herders("info"), k.ctl_all]
        return [
            _rule(f"{role}-put", ["put"], own),
            _rule(f"{role}-sub", ["declare_subscriber"], subs),
            _rule(f"{role}-query", ["query"], [k.world_scenario]),
            _rule(f"{role}-token", ["liveliness_token"], [k.alive_herder(i)]),
        ]
    watch = [
        _rule(f"{role}-sub", ["declare_subscriber", "query"], [k.all]),
        _rule(f"{role}-token", ["liveliness_token"], [k.monitor_all]),  # a recorder's or viewer's readiness
    ]
    if role == "operator":
        return [_rule("operator-put", ["put"], [k.ctl_start, k.ctl_stop]), *watch]
    if role == "monitor":
        return watch
    if role == "router":
        return [_rule("router-all", MESSAGES, [k.all, k.alive_all])]
    raise ValueError(f"unknown role {role!r}")


def access_control(herders: int, run: str | None = None) -> dict[str, Any]:
    """The ``access_control`` block of a run of ``herders`` herders (for ``run``, or any run id)."""
    k = _keys(run)
    members = roles(herders)
    rules: list[Rule] = [_rule("egress", MESSAGES, [k.all, k.alive_all], flow="egress")]
    policies: list[dict[str, Any]] = []
    shared = {"roster": _roster(k)[0]}
    rules.append(shared["roster"])
    for role in members:
        own = _role_rules(role, k)
        rules += own
        watches = role not in ("router",)
        policies.append(
            {
                "id": f"{role}-policy",
                "rules": ["egress", *(["roster"] if watches else []), *(r["id"] for r in own)],
                "subjects": [role],
            }
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [{"id": role, "cert_common_names": [role]} for role in members],
        "policies": policies,
    }


def tls_settings(identity: Identity) -> dict[str, Any]:
    """The ``transport/link/tls`` block of one process: its key and certificate on both sides of every link,
    the run's authority for the other side's, and mutual authentication.

    Server names are not checked (``verify_name_on_connect: false``): a run's authority issues certificates
    to roles, not to host names, and which role is on the other end is what the access control checks.
    Links close when the other side's certificate expires."""
    return {
        "root_ca_certificate": identity.ca,
        "listen_private_key": identity.key,
        "listen_certificate": identity.cert,
        "enable_mtls": True,
        "connect_private_key": identity.key,
        "connect_certificate": identity.cert,
        "verify_name_on_connect": False,
        "close_link_on_expiration": True,
    }


def zenoh_json5(identity: Identity, max_message_bytes: int) -> str:
    """A Zenoh config file for one role of a certificate folder (what ``--tls DIR`` applies), for tools that
    take a Zenoh config: mutual TLS only (``transport/link/protocols: ["tls"]``), the message-size limit, and
    the access control. Endpoints are left to the command line (``--listen``/``--connect``)."""
    conf = {
        "transport": {
            "link": {
                "protocols": ["tls"],
                "tls": tls_settings(identity),
                "rx": {"max_message_size": max_message_bytes},
            }
        },
        "access_control": access_control(identity.herders, identity.run),
    }
    head = (
        f"// Zenoh 1.x config of the role {identity.role!r} (cic-swarm certs): mutual TLS + access control.\n"
        "// Add listen/connect endpoints (tls/HOST:PORT); generated, do not edit (run `cic-swarm certs` again).\n"
    )
    return head + json.dumps(conf, indent=2) + "\n"


def zenoh_settings(identity: Identity) -> tuple[tuple[str, str], ...]:
    """The secure profile of one process as Zenoh ``(path, JSON value)`` settings
    (:attr:`cic_swarm.transport.zenoh_bus.BusConfig.settings`): TLS only, mutual authentication with the
    run's authority, and the run's access control."""
    return (
        ("transport/link/protocols", json.dumps(["tls"])),
        ("transport/link/tls", json.dumps(tls_settings(identity))),
        ("access_control", json.dumps(access_control(identity.herders, identity.run))),
    )
