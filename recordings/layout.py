"""The Foxglove layout of a run: the package's template with the run's own topics, written beside each recording.

`layout_bytes(keys, sc)` fills the template (`recordings/layout.json`) for the run's key prefix, so a run with
`--prefix other` gets a layout whose every topic is in its recording; `layout_path(out)` is where it goes
(`run.mcap` -> `run.layout.json`). The recording carries the same layout as an attachment.
"""

from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

from schemas.keys import DEFAULT_PREFIX, Keys
from schemas.scenario import Scenario


def template() -> dict:
    return json.loads(resources.files("recordings").joinpath("layout.json").read_text())


def layout(keys: Keys, sc: Scenario) -> dict:
    """The template with every `plume/...` topic moved under the run's prefix."""
    text = json.dumps(template())
    if keys.prefix != DEFAULT_PREFIX:
        text = text.replace(f'"{DEFAULT_PREFIX}/', f'"{keys.prefix}/')
    return json.loads(text)


def layout_bytes(keys: Keys, sc: Scenario) -> bytes:
    return (json.dumps(layout(keys, sc), indent=1) + "\n").encode()


def layout_path(out: str | Path) -> Path:
    return Path(out).with_suffix(".layout.json")
