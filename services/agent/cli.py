"""`plume-agent --id I`: one robot process."""

from __future__ import annotations

from services.cli import Parser, add_node_args, bus_params, controller_arg, guarded, positive_int, scenario_resolver


def main(argv: list[str] | None = None) -> int:
    from services.node import block_signals, setup_logging  # noqa: PLC0415

    block_signals()
    setup_logging()
    p = Parser(prog="plume-agent", description="One robot: its controller, fed by its own sensors and its "
                                               "neighbours' payloads; publishes its command and its payloads to "
                                               "its neighbours.")
    p.add_argument("--id", "-i", type=positive_int, required=True, metavar="I", help="robot id, 1..N")
    add_node_args(p)
    a = p.parse_args(argv)

    def body() -> int:
        from services.agent import node  # noqa: PLC0415
        params = bus_params(a)
        resolve = scenario_resolver(a, robot_id=a.id)
        return node.run(None, a.id, params, a.prefix, a.wait, controller=controller_arg(a), resolve=resolve)

    return guarded(body)
