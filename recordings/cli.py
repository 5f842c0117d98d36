"""`plume-record`: the recorder process (and `--recover`, a cut-short file rewritten whole)."""

from __future__ import annotations

import sys
from pathlib import Path

from services.cli_common import Parser, UsageError, guarded


def record_main(argv: list[str] | None = None) -> int:
    from recordings import recorder  # noqa: PLC0415
    from services.bus import BusParams  # noqa: PLC0415
    from services.nodes_cli import add_node_args, resolve_scenario  # noqa: PLC0415

    p = Parser(prog="plume-record", description="Record every message of a run, unchanged, to an MCAP file "
                                                "(a channel per key expression, with its schema).")
    p.add_argument("--out", "-o", type=Path, required=True, metavar="PATH.mcap")
    add_node_args(p)
    a = p.parse_args(argv)

    def body() -> int:
        if a.out.exists() and a.out.is_dir():
            raise UsageError(f"--out {a.out} is a directory")
        params = BusParams.from_args(a)
        sc = resolve_scenario(a, params)
        a.out.parent.mkdir(parents=True, exist_ok=True)
        return recorder.run(sc, a.out, params, a.prefix, command=["plume-record", *(argv or sys.argv[1:])])

    return guarded(body)
