"""`plume-agent --id I`: one robot process."""

from __future__ import annotations

from services.cli_common import Parser, UsageError, guarded, positive_int


def main(argv: list[str] | None = None) -> int:
    from services.agent import node  # noqa: PLC0415
    from services.bus import BusParams  # noqa: PLC0415
    from services.nodes_cli import add_node_args, resolve_scenario  # noqa: PLC0415

    p = Parser(prog="plume-agent", description="One robot: its observer and control law, fed by its own sensors "
                                               "and its neighbours' messages; publishes its command and its "
                                               "messages to its neighbours.")
    p.add_argument("--id", "-i", type=positive_int, required=True, metavar="I", help="robot id, 1..N")
    add_node_args(p)
    a = p.parse_args(argv)

    def body() -> int:
        params = BusParams.from_args(a)
        sc = resolve_scenario(a, params)
        if a.id > sc.robots.count:
            raise UsageError(f"--id {a.id}: the scenario has robots 1..{sc.robots.count}")
        return node.run(sc, a.id, params, a.prefix)

    return guarded(body)
