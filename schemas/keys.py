"""Key expressions: the only place they are spelled.

All keys sit under a prefix (default "plume") so that several runs can share a router.
Robot i publishes only `robot/i/cmd` and `robot/i/to/j` for its current neighbours j.
"""

from __future__ import annotations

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
    def control(self) -> str:
        """Topology and Stop messages."""
        return f"{self.prefix}/clock/control"

    # environment
    @property
    def env_done(self) -> str:
        return f"{self.prefix}/env/done"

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
