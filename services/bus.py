"""The one module that speaks Zenoh: sessions, counted blocking publishers, queued subscribers.

Every program takes the zenoh examples' flags: `--connect ENDPOINT`, `--listen ENDPOINT`, `--config FILE`
(plume-up hands each process a file with its own credentials and the TLS CA: `services.acl`).
Multicast scouting is always off: a run never depends on anything outside the endpoints it is given.
Callbacks only put (key, bytes) on a queue; decoding and all work happen on the process's own thread.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import queue
import re
import socket
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from services.acl import INSECURE_WARNING
from services.cli_common import BusError

_ENDPOINT = re.compile(r"^(tcp|udp|tls|quic|unixsock-stream)/(\[[0-9a-fA-F:]+\]|[A-Za-z0-9_.\-]+):(\d{1,5})(#.*)?$")


def check_endpoint(e: str) -> str:
    """Validate a zenoh endpoint such as tcp/127.0.0.1:7447 (argparse type)."""
    m = _ENDPOINT.match(e)
    if not m or not 0 < int(m.group(3)) < 65536:
        raise argparse.ArgumentTypeError(f"{e!r} is not an endpoint like tcp/127.0.0.1:7447")
    return e


def add_bus_args(p: argparse.ArgumentParser, default_connect: str | None = "tcp/127.0.0.1:7447") -> None:
    g = p.add_argument_group("zenoh session (as in the zenoh examples)")
    g.add_argument("--connect", "-e", action="append", type=check_endpoint, default=None, metavar="ENDPOINT",
                   help=f"endpoint to connect to, repeatable (default {default_connect})")
    g.add_argument("--listen", "-l", action="append", type=check_endpoint, default=None, metavar="ENDPOINT",
                   help="endpoint to listen on, repeatable")
    g.add_argument("--config", "-c", type=Path, default=None, metavar="FILE",
                   help="a zenoh JSON5 configuration file; the flags above override it")
    g.add_argument("--prefix", default="plume", help="key-expression prefix of the run (default plume)")
    g.add_argument("--insecure", action="store_true",
                   help="this run has no access control (plume-up --insecure passes it on): say so on stderr")
    p.set_defaults(_default_connect=default_connect)


@dataclass(frozen=True)
class BusParams:
    mode: str = "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: Path | None = None
    extra: tuple[tuple[str, str], ...] = ()  # (json5 path, json5 value), e.g. access control
    insecure: bool = False  # the run has no access control: only a warning (credentials come with config_file)

    @classmethod
    def from_args(cls, a: argparse.Namespace, mode: str = "client") -> BusParams:
        connect = a.connect if a.connect else ([a._default_connect] if a._default_connect else [])
        return cls(mode=mode, connect=tuple(connect), listen=tuple(a.listen or ()), config_file=a.config,
                   insecure=getattr(a, "insecure", False))

    def to_cli(self) -> list[str]:
        out: list[str] = []
        for e in self.connect:
            out += ["--connect", e]
        for e in self.listen:
            out += ["--listen", e]
        if self.config_file:
            out += ["--config", str(self.config_file)]
        return [*out, "--insecure"] if self.insecure else out


def make_config(p: BusParams) -> zenoh.Config:
    if p.config_file is not None:
        try:
            conf = zenoh.Config.from_file(str(p.config_file))
        except Exception as e:
            raise BusError(f"zenoh config {p.config_file}: {e}") from None
    else:
        conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(p.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if p.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(p.connect)))
    if p.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(p.listen)))
    for path, value in p.extra:
        conf.insert_json5(path, value)
    return conf


def port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


@dataclass
class Counts:
    published: Counter = field(default_factory=Counter)
    received: Counter = field(default_factory=Counter)


class Publisher:
    """A blocking, counted publisher on one key (control-plane traffic is never dropped)."""

    def __init__(self, session: zenoh.Session, key: str, counts: Counts) -> None:
        self._pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                              reliability=zenoh.Reliability.RELIABLE)
        self.key = key
        self._counts = counts

    def put(self, data: bytes) -> None:
        self._pub.put(data)
        self._counts.published[self.key] += 1

    def undeclare(self) -> None:
        self._pub.undeclare()


PARENT_GONE = "@parent-gone"  # inbox key: the plume-up that started this process has died


def _watch_parent(inbox: queue.Queue, pid: int) -> None:
    """plume-up sets PLUME_PARENT_PID; if that process disappears, tell the node's loop to finish."""
    while True:
        time.sleep(0.5)
        if os.getppid() != pid:
            inbox.put((PARENT_GONE, b""))
            return


@functools.cache  # once per process, however many sessions it opens
def _warn_insecure() -> None:
    print(INSECURE_WARNING, file=sys.stderr, flush=True)


class Node:
    """One process's session. Use as a context manager so the session is always closed."""

    def __init__(self, params: BusParams) -> None:
        try:
            self.session = zenoh.open(make_config(params))
        except Exception as e:
            where = ", ".join(params.connect or params.listen) or "default endpoints"
            hint = "" if params.mode == "router" else " (is the router up, and does it accept these credentials?)"
            raise BusError(f"cannot open a zenoh session ({params.mode}, {where}): {e}{hint}") from None
        if params.insecure:
            _warn_insecure()
        self.counts = Counts()
        self.inbox: queue.Queue = queue.Queue()
        self._pubs: dict[str, Publisher] = {}
        self._keep: list[object] = []
        parent = os.environ.get("PLUME_PARENT_PID")
        if params.mode != "router" and parent and parent.isdigit():
            threading.Thread(target=_watch_parent, args=(self.inbox, int(parent)), daemon=True).start()

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self.session is not None:
            self._keep.clear()
            self.session.close()
            self.session = None

    def publisher(self, key: str) -> Publisher:
        p = self._pubs.get(key)
        if p is None:
            p = self._pubs[key] = Publisher(self.session, key, self.counts)
        return p

    def put(self, key: str, data: bytes) -> None:
        self.publisher(key).put(data)

    def subscribe(self, key: str, to: queue.Queue | None = None) -> None:
        """Deliver (key, payload bytes) of every sample on `key` to a queue (default: self.inbox)."""
        q = self.inbox if to is None else to
        counts = self.counts.received

        def on_sample(s: zenoh.Sample) -> None:
            k = str(s.key_expr)
            counts[k] += 1
            q.put((k, s.payload.to_bytes()))

        self._keep.append(self.session.declare_subscriber(key, on_sample))

    def token(self, key: str) -> None:
        """Declare a liveliness token: it disappears when this process dies."""
        self._keep.append(self.session.liveliness().declare_token(key))

    def watch_liveliness(self, key: str, on_change: Callable[[str, bool], None]) -> None:
        """Call on_change(key, alive) for every token matching `key`, including those already present."""

        def cb(s: zenoh.Sample) -> None:
            on_change(str(s.key_expr), s.kind == zenoh.SampleKind.PUT)

        self._keep.append(self.session.liveliness().declare_subscriber(key, cb, history=True))

    def serve(self, key: str, reply: Callable[[], bytes]) -> None:
        """Answer queries on `key` with reply()."""

        def cb(q: zenoh.Query) -> None:
            q.reply(key, reply())

        self._keep.append(self.session.declare_queryable(key, cb))

    def query(self, key: str, timeout: float) -> bytes | None:
        for r in self.session.get(key, timeout=timeout):
            if r.ok is not None:
                return r.ok.payload.to_bytes()
        return None


def open_router(listen: list[str], extra: tuple[tuple[str, str], ...] = ()) -> Node:
    """The embedded router: a session in router mode that listens on `listen`; `extra` may hold access control
    (`services.acl.Access.router`). With RUST_LOG set (e.g. zenoh::net::routing::interceptor=trace), zenoh logs
    to stdout: that is where the router names each access it denies (user, message kind, key)."""
    zenoh.try_init_log_from_env()
    return Node(BusParams(mode="router", listen=tuple(listen), extra=extra))
