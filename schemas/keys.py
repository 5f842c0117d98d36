"""Key expressions: the only place they are spelled.

All keys sit under a prefix (default "plume") so that several runs can share a router.
Robot i publishes only `robot/i/cmd` and `robot/i/to/j` for its current neighbours j.
"""

from __future__ import annotations

from schemas import messages as m

DEFAULT_PREFIX = "plume"


class Keys:
    def __init__(self, prefix: str = DEFAULT_PREFIX) -> None:
        if not prefix or any(ch in prefix for ch in "*$?#") or prefix.startswith("/") or prefix.endswith("/"):
            raise ValueError(f"bad key prefix {prefix!r}")
        self.prefix = prefix

    # coordinator
    @property
    def tick(self) -> str:
        return f"{self.prefix}/clock/tick"

    @property
    def topology(self) -> str:
        return f"{self.prefix}/clock/topology"

    @property
    def stop(self) -> str:
        return f"{self.prefix}/clock/stop"

    # environment
    @property
    def env_done(self) -> str:
        return f"{self.prefix}/env/done"

    @property
    def env_status(self) -> str:
        """Queryable of the environment: the step it is collecting and the robots it still waits for."""
        return f"{self.prefix}/env/status"

    @property
    def truth(self) -> str:
        return f"{self.prefix}/env/truth"

    @property
    def field(self) -> str:
        """FieldSnapshot messages."""
        return f"{self.prefix}/env/field"

    def sensors(self, i: int) -> str:
        return f"{self.prefix}/robot/{i}/sensors"

    # robots
    def cmd(self, i: int) -> str:
        return f"{self.prefix}/robot/{i}/cmd"

    @property
    def all_cmds(self) -> str:
        return f"{self.prefix}/robot/*/cmd"

    def to(self, sender: int, receiver: int) -> str:
        return f"{self.prefix}/robot/{sender}/to/{receiver}"

    def inbox(self, receiver: int) -> str:
        """What robot `receiver` subscribes to for its neighbours' messages."""
        return f"{self.prefix}/robot/*/to/{receiver}"

    @property
    def scenario(self) -> str:
        """Queryable of the coordinator: the run's scenario as JSON (so a remote agent needs only --connect)."""
        return f"{self.prefix}/clock/scenario"

    # everyone
    @property
    def errors(self) -> str:
        return f"{self.prefix}/analysis/errors"

    @property
    def diagnostics(self) -> str:
        return f"{self.prefix}/diagnostics"

    @property
    def everything(self) -> str:
        return f"{self.prefix}/**"

    @property
    def rejected(self) -> str:
        """In recordings only: payloads that arrived on a key but were not a valid message of its type."""
        return f"{self.prefix}/rejected"

    def stats(self, source: str) -> str:
        return f"{self.prefix}/stats/{source}"

    def kind_of(self, key: str) -> type | None:
        """The message type carried on a key, or None for a key that is not ours."""
        if not key.startswith(self.prefix + "/"):
            return None
        parts = key[len(self.prefix) + 1:].split("/")
        match parts:
            case ["clock", "tick"]:
                return m.Tick
            case ["clock", "topology"]:
                return m.Topology
            case ["clock", "stop"]:
                return m.Stop
            case ["env", "done"]:
                return m.EnvDone
            case ["env", "truth"]:
                return m.Truth
            case ["env", "field"]:
                return m.FieldSnapshot
            case ["robot", i, "sensors"] if i.isdigit():
                return m.Sensors
            case ["robot", i, "cmd"] if i.isdigit():
                return m.Command
            case ["robot", i, "to", j] if i.isdigit() and j.isdigit():
                return m.NeighbourMsg
            case ["analysis", "errors"]:
                return m.Errors
            case ["diagnostics"]:
                return m.Diagnostic
            case ["stats", _]:
                return m.Stats
        return None

    def alive(self, role: str, i: int | None = None) -> str:
        """Liveliness token of a process: role is env | coordinator | recorder | robot."""
        return f"{self.prefix}/alive/{role}" + ("" if i is None else f"/{i}")

    @property
    def alive_all(self) -> str:
        return f"{self.prefix}/alive/**"

    def parse_robot(self, key: str) -> tuple[int, str, int | None]:
        """'plume/robot/3/to/4' -> (3, 'to', 4); 'plume/robot/3/cmd' -> (3, 'cmd', None)."""
        parts = key[len(self.prefix) + 1:].split("/")
        if len(parts) < 3 or parts[0] != "robot":
            raise ValueError(f"not a robot key: {key}")
        i = int(parts[1])
        if parts[2] == "to" and len(parts) == 4:
            return i, "to", int(parts[3])
        return i, parts[2], None
