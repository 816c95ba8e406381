"""The roles of a locked-down deployment, what each may do on the router, and the Zenoh
configurations that say so.

Every process logs in to the router with its role's user name and password (Zenoh's `usrpwd`);
the router's access-control list, default deny, lets each role do exactly what the services of
that role declare (shared/service.py, each service's cli.py) on keys under `cofuse/{site}/`, and
nothing else: ROLES below, tabulated in docs/security.md. A role that runs cofuse services also
declares each service's liveliness token `alive/{service}/*` and publishes its Health on
`health/{service}/*`. The router itself needs no login. Zenoh's ACL silently refuses a
subscription wider than what is allowed (a `**` subscriber gets nothing), so every service
subscribes to exactly its keys.
"""

from __future__ import annotations

from dataclasses import dataclass

from cofuse.shared import keys

ANY_SITE = keys.ANY


@dataclass(frozen=True)
class Role:
    """What one role may do; key expressions are relative to `cofuse/{site}/`."""

    name: str
    summary: str
    publish: tuple[str, ...] = ()
    subscribe: tuple[str, ...] = ()
    query: tuple[str, ...] = ()
    """Keys it may query (get), receiving the replies."""
    serve: tuple[str, ...] = ()
    """Keys it may answer queries on (a queryable)."""
    services: tuple[str, ...] = ()
    """cofuse services run with this role: their liveliness token and Health key."""
    watch_liveliness: tuple[str, ...] = ()
    """Liveliness keys it may subscribe to and query."""
    tokens: tuple[str, ...] = ()
    """Liveliness tokens it may declare besides its services' `alive/` ones."""


MODEL = "calibration/model"
ROLES: tuple[Role, ...] = (
    Role("gateway", "ingest beside a coordinator: RSS batches and calibration samples",
         publish=("rss/**", "calibration/samples/**"), services=("ingest",)),
    Role("attitude", "the attitude publisher of a mobile node",
         publish=("attitude/**",), services=("attitude",)),
    Role("calibrate", "the calibration service: the path-loss model",
         publish=(MODEL,), serve=(MODEL,), subscribe=("calibration/samples/**", "rss/**"),
         services=("calibrate",)),
    Role("fuser", "the fuser: readings, attitude and the model in, estimates out; the last "
         "estimates (to continue a formation taken over) and the other fusers' shard tokens",
         publish=("estimate/**",), subscribe=("rss/**", "attitude/**", MODEL),
         query=(MODEL, "estimate/*"), services=("fuse",), watch_liveliness=("shard/fuse/*",),
         tokens=("shard/fuse/*",)),
    Role("consumer", "a reader of the positions and the services' health",
         subscribe=("estimate/**", "health/**")),
    Role("viz", "the Rerun logger",
         subscribe=("estimate/**", "truth/**", "rss/**", MODEL), query=(MODEL,),
         services=("viz",)),
    Role("record", "the recorder of a live run",
         subscribe=("rss/**", "attitude/**", "calibration/samples/**", MODEL, "truth/**",
                    "estimate/**"), query=(MODEL,), services=("record",)),
    Role("sim", "the simulated coordinator and IMUs of `cofuse up`: ground truth",
         publish=("truth/**",), services=("sim-coordinator", "sim-imu")),
    Role("monitor", "`cofuse up`'s status: estimates, truth, health and liveliness",
         subscribe=("estimate/**", "truth/**", "health/**"), watch_liveliness=("alive/**",)),
)
ROLE_BY_NAME = {role.name: role for role in ROLES}

# What each right allows, seen from the router: `ingress` is what the role's session sends to the
# router, `egress` what the router sends to it. A publisher is also told of the subscribers
# (egress declare_subscriber) so that Zenoh's write filtering lets its samples out; of every
# subscriber under cofuse/{site}/, because a subscription such as health/*/* is wider than the
# publisher's own health/fuse/* and the ACL would refuse to announce it.
_RIGHTS: dict[str, tuple[tuple[str, tuple[str, ...]], ...]] = {
    "publish": (("ingress", ("put",)),),
    "learn_subscribers": (("egress", ("declare_subscriber",)),),
    "subscribe": (("ingress", ("declare_subscriber",)), ("egress", ("put",))),
    "query": (("ingress", ("query",)), ("egress", ("reply", "declare_queryable"))),
    "serve": (("ingress", ("declare_queryable", "reply")), ("egress", ("query",))),
    "token": (("ingress", ("liveliness_token",)),),
    "watch_liveliness": (("ingress", ("declare_liveliness_subscriber", "liveliness_query")),
                         ("egress", ("liveliness_token", "reply"))),
}


def _under(site: str, relative: str) -> str:
    return f"{keys.ROOT}/{site}/{relative}"


def role_rights(role: Role) -> dict[str, tuple[str, ...]]:
    """Right -> relative key expressions, the service keys included."""
    health = tuple(f"health/{service}/*" for service in role.services)
    return {
        "publish": role.publish + health,
        "learn_subscribers": ("**",) if role.publish + health else (),
        "subscribe": role.subscribe,
        "query": role.query,
        "serve": role.serve,
        "token": tuple(f"alive/{service}/*" for service in role.services) + role.tokens,
        "watch_liveliness": role.watch_liveliness,
    }


def access_control(roles: tuple[Role, ...], users: dict[str, str], site: str = ANY_SITE) -> dict:
    """The router's `access_control` section: default deny, and per role one allow rule per
    right and direction, for the subject whose user name is `users[role.name]`."""
    rules, subjects, policies = [], [], []
    for role in roles:
        role_rules = []
        for right, key_exprs in role_rights(role).items():
            if not key_exprs:
                continue
            for flow, messages in _RIGHTS[right]:
                rule_id = f"{role.name}-{right}-{flow}"
                rules.append({"id": rule_id, "permission": "allow", "flows": [flow],
                              "messages": list(messages),
                              "key_exprs": [_under(site, k) for k in key_exprs]})
                role_rules.append(rule_id)
        subjects.append({"id": role.name, "usernames": [users[role.name]]})
        policies.append({"id": role.name, "rules": role_rules, "subjects": [role.name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def router_config(listen: str, certificate: str, private_key: str, dictionary_file: str,
                  acl: dict) -> dict:
    """The router's Zenoh configuration: TLS only, user/password from `dictionary_file`, `acl`,
    no multicast scouting."""
    return {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"protocols": ["tls"],
                     "tls": {"listen_certificate": certificate,
                             "listen_private_key": private_key}},
            "auth": {"usrpwd": {"dictionary_file": dictionary_file}},
        },
        "access_control": acl,
    }


def client_config(connect: str, root_ca: str, user: str, password: str) -> dict:
    """A role's Zenoh configuration: a client of the TLS router, logged in as `user`."""
    return {
        "mode": "client",
        "connect": {"endpoints": [connect]},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {
            "link": {"protocols": ["tls"], "tls": {"root_ca_certificate": root_ca}},
            "auth": {"usrpwd": {"user": user, "password": password}},
        },
    }
