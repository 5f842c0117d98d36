"""Access control of a run: one user per process, a default-deny Zenoh policy, per-process bus configs.

Pure: no zenoh here (`services.bus` inserts what this returns into the router's configuration). plume-up
makes credentials for one run only, in a directory only its owner can read (0700, files 0600), removed when
the run ends; the router checks every message against `router_acl`, so each process may publish, subscribe,
query and declare liveliness tokens only on the keys `grants` lists for it. Anything else is dropped by the
router, silently for the sender; a session without credentials or with a wrong password is refused.

The chain can heal: when robot i is lost, i-1 and i+1 become neighbours, and the boundary robots are linked
to each other, so after enough losses any two robots may be neighbours. A Zenoh policy is fixed when the
router starts, so robot i may put `env/in/cmd/i` and `robot/*/in/from/i` (one key expression: its messages to
any robot), and nothing else under `robot/` or `env/`. The ACL makes the sender's key its identity (only robot
i's credentials can put `.../from/i` or `cmd/i`, and `schemas.validate` checks that the message names the same
robot); who may hear it is the receivers' subscriptions (robot j reads only `robot/j/in/**`), and which robots
are *current* neighbours is enforced by the receiver, whose mailbox refuses, counts and reports a message from a
robot that is not its neighbour in the chain in force (`services.agent.node.Mailbox.offer`). The policy was once
`robot/j/in/from/i` for every other robot j: N - 1 key expressions a robot, N^2 in all, which at 1000 robots
took 5.6 s to write and 12.7 s for the router to load (`python -m benchmarks.acl_cost`), now 0.4 and 0.9 s.

A denied message is dropped at the router without a word to the sender; with RUST_LOG set to
`zenoh::net::routing::interceptor=trace`, the router's log (plume-up's stdout) names the user, the message
kind and the key once per key expression it declares, and each refused message by its session's id.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import secrets
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from schemas.keys import COORDINATOR, ENV, RECORDER, Keys, participants, robot_id
from services.errors import UsageError

INSECURE_WARNING = ("WARNING: access control is OFF for this run (--insecure): any process that reaches the router "
                    "may publish and read every key")
USERS_FILE = "users.txt"  # the router's usrpwd dictionary, `user:password` per line; its presence means ACL on
# The users of a run: one per participant, `schemas.keys.participants` (plume-up itself is the router: no user).


@dataclass(frozen=True)
class Grants:
    """What one process may do on the bus; each entry a key expression under the run's prefix."""

    put: tuple[str, ...] = ()      # publish
    receive: tuple[str, ...] = ()  # declare a subscriber, and be delivered samples
    query: tuple[str, ...] = ()    # send queries, and get their replies
    serve: tuple[str, ...] = ()    # declare a queryable, get queries, reply
    token: tuple[str, ...] = ()    # declare a liveliness token
    watch: tuple[str, ...] = ()    # declare a liveliness subscriber, and be told of tokens


def grants(keys: Keys, name: str, robot_ids: Sequence[int]) -> Grants:
    """Exactly what process `name` declares, puts and gets (read from the nodes; a denial would hang it)."""
    ids = list(robot_ids)
    own = (keys("diagnostics"), keys("stats", name=name))  # every process: its diagnostics and its final Stats
    coordinator_token = (keys.alive(COORDINATOR),)  # anyone may watch the clock's token (fault handling)
    flush = (keys("flush"),)  # every process: the round trip through the router after its last message
    join = (keys("join"), *flush)  # to join the run
    if name == COORDINATOR:
        return Grants(put=(keys("tick"), keys("start"), keys("topology"), keys("stop"), *own),
                      receive=(keys.inbox("clock"), keys("stop")), query=(keys("status"), *flush),
                      serve=(keys("join"),), token=coordinator_token, watch=(keys.alive_all,))
    if name == ENV:
        return Grants(put=(keys("truth"), keys("field"), keys("flow"), keys("links"), keys("done"), keys.any("sensors"),
                           *own),
                      receive=(keys.inbox("env"), keys("stop"), keys("topology")), query=join,
                      serve=(keys("status"),), token=(keys.alive(ENV),), watch=coordinator_token)
    if name == RECORDER:  # receives everything; puts a Stop only when its disk fails
        return Grants(put=(keys("stop"), *own), receive=(keys.everything,), query=join,
                      token=(keys.alive(RECORDER),), watch=coordinator_token)
    rid = robot_id(name)
    if rid is None:
        raise ValueError(f"unknown process {name!r}")
    if rid not in ids:
        raise ValueError(f"{name} is not a process of a run with robots {ids}")
    return Grants(put=(keys("cmd", i=rid), keys.any("neighbour", j=rid), *own),
                  receive=(keys.inbox("robot", rid), keys("topology"), keys("stop")), query=join,
                  token=(keys.alive("robot", rid),), watch=coordinator_token)


# (zenoh message kinds, flow, which Grants field): ingress is what the process sends to the router,
# egress what the router sends to it.
_RULES = (
    (("put",), "ingress", "put"),
    (("declare_subscriber",), "ingress", "receive"),
    (("put",), "egress", "receive"),
    (("query",), "ingress", "query"),
    (("reply",), "egress", "query"),
    (("declare_queryable", "reply"), "ingress", "serve"),
    (("query",), "egress", "serve"),
    (("liveliness_token",), "ingress", "token"),
    (("declare_liveliness_subscriber", "liveliness_query"), "ingress", "watch"),
    (("liveliness_token",), "egress", "watch"),
)


def router_acl(prefix: str, robot_ids: Sequence[int]) -> dict:
    """The router's `access_control` section: default deny, one subject (username) and policy per process.

    Every process may also be told which subscribers and queryables exist under the prefix (egress
    declarations, no data): a Zenoh publisher that has not seen a matching subscriber sends nothing.
    """
    keys = Keys(prefix)
    rules = [{"id": "declarations", "messages": ["declare_subscriber", "declare_queryable"], "flows": ["egress"],
              "permission": "allow", "key_exprs": [keys.everything]}]
    subjects, policies = [], []
    for name in participants(robot_ids):
        g = grants(keys, name, robot_ids)
        ids = []
        for messages, flow, field in _RULES:
            if ke := getattr(g, field):
                ids.append(f"{name} {flow} {'+'.join(messages)}")
                rules.append({"id": ids[-1], "messages": list(messages), "flows": [flow], "permission": "allow",
                              "key_exprs": list(ke)})
        subjects.append({"id": name, "usernames": [name]})
        policies.append({"id": name, "rules": ["declarations", *ids], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


@dataclass(frozen=True)
class Tls:
    """Certificate files of a TLS router: its certificate chain, its private key, and the CA clients trust."""

    cert: Path
    key: Path
    ca: Path


def client_config(user: str | None = None, password: str | None = None, ca_pem: bytes | None = None) -> dict:
    """A process's zenoh configuration (JSON5 file contents): a client, no multicast scouting, no shared memory,
    its credentials, and the CA that signed the router's certificate, inline, so that the one file is all a
    process on another host needs besides --connect. It is used as written (services.bus.make_config)."""
    transport: dict = {"shared_memory": {"enabled": False},
                       "link": {"tx": {"queue": {"congestion_control": {"block": {"wait_before_close": 60_000_000}}}}}}
    if user is not None:
        transport["auth"] = {"usrpwd": {"user": user, "password": password}}
    if ca_pem is not None:
        transport["link"]["tls"] = {"root_ca_certificate_base64": base64.b64encode(ca_pem).decode()}
    return {"mode": "client", "scouting": {"multicast": {"enabled": False}}, "transport": transport}


def router_inserts(users_file: Path | None, acl: dict | None, tls: Tls | None) -> tuple[tuple[str, str], ...]:
    """(json5 path, json5 value) pairs for `services.bus.open_router`."""
    out: list[tuple[str, str]] = []
    if users_file is not None:
        out.append(("transport/auth/usrpwd/dictionary_file", json.dumps(str(users_file))))
    if acl is not None:
        out.append(("access_control", json.dumps(acl)))
    if tls is not None:
        out += [("transport/link/tls/listen_certificate", json.dumps(str(tls.cert))),
                ("transport/link/tls/listen_private_key", json.dumps(str(tls.key)))]
    return tuple(out)


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        os.fchmod(fd, 0o600)  # also when the file was there before
        f.write(text)


def make_credentials(directory: Path, names: Sequence[str]) -> dict[str, tuple[str, str]]:
    """A fresh random password per name; the router's dictionary written to `directory`/users.txt (0600)."""
    creds = {n: (n, secrets.token_urlsafe(24)) for n in names}  # url-safe: never the ':' of the file format
    _write_private(directory / USERS_FILE, "".join(f"{u}:{p}\n" for u, p in creds.values()))
    return creds


def credentials_dir(out: Path) -> Path:
    """Where plume-up keeps a run's credentials and bus configs: beside the recording, for the run only."""
    return out.with_suffix(".credentials")


def config_file(directory: Path, name: str) -> Path:
    return directory / f"{name}.json5"


@dataclass(frozen=True)
class Access:
    directory: Path
    router: tuple[tuple[str, str], ...]  # inserts into the router's configuration
    secure: bool


@contextlib.contextmanager
def run_access(directory: Path, prefix: str, robot_ids: Sequence[int], secure: bool = True,
               tls: Tls | None = None) -> Iterator[Access]:
    """Credentials, policy and per-process configs of one run, in `directory` (0700), removed at the end."""
    if directory.exists():  # left by a plume-up killed with -9: old passwords of a dead router
        if not directory.is_dir() or any(f.name != USERS_FILE and f.suffix != ".json5" for f in directory.iterdir()):
            raise UsageError(f"{directory} is in the way of the run's credentials and is not plume-up's: move it")
        shutil.rmtree(directory)
    directory.mkdir(mode=0o700, parents=True)
    os.chmod(directory, 0o700)  # whatever the umask
    try:
        ca = tls.ca.read_bytes() if tls else None
        names = participants(robot_ids)
        creds = make_credentials(directory, names) if secure else dict.fromkeys(names, (None, None))
        for name, (user, password) in creds.items() if secure or tls else ():
            _write_private(config_file(directory, name), json.dumps(client_config(user, password, ca), indent=1))
        users = directory / USERS_FILE if secure else None
        yield Access(directory, router_inserts(users, router_acl(prefix, robot_ids) if secure else None, tls), secure)
    finally:
        shutil.rmtree(directory, ignore_errors=True)


def child_args(directory: Path, name: str) -> list[str]:
    """Bus flags of process `name` started by plume-up: its config (credentials, CA), or `--insecure`."""
    f = config_file(directory, name)
    args = ["--config", str(f)] if f.exists() else []
    return args if (directory / USERS_FILE).exists() else [*args, "--insecure"]
