"""The coordinator's join queryable, without a bus: who is let into a run and what each is told."""

from __future__ import annotations

import json
import logging

import msgspec

from schemas import messages as m
from schemas import scenario as scn
from services.coordinator.node import Admission


class _Rep:
    log = logging.getLogger("test.admission")


def _ask(adm: Admission, **hello) -> m.Welcome:
    return m.decoder(m.Welcome).decode(adm.reply(json.dumps({"protocol": m.PROTOCOL, **hello}).encode()))


def _admission(robots: int = 3) -> Admission:
    return Admission(scn.with_overrides(scn.load("paper-multi"), robots=robots), _Rep())


def test_a_participant_of_the_run_is_welcomed_with_the_scenario():
    adm = _admission()
    w = _ask(adm, name="robot-2", controller="paper", payload_kind="plume.PaperPayload")
    assert w.accepted and w.protocol == m.PROTOCOL
    assert msgspec.convert(w.scenario, scn.Scenario).robots.count == 3
    assert adm.members["robot-2"].controller == "paper"


def test_refusals_are_one_line_naming_why():
    adm = _admission()
    cases = [({"protocol": 1, "name": "robot-1"}, "robot-1 speaks protocol 1, this run speaks 2"),
             ({"name": "robot-9"}, "'robot-9' is not a participant of this run"),
             ({"name": "robot-1", "colour": "red"}, "its Hello is not valid")]
    for hello, says in cases:
        w = m.decoder(m.Welcome).decode(adm.reply(json.dumps({"protocol": m.PROTOCOL, **hello}).encode()))
        assert not w.accepted and says in w.reason and "\n" not in w.reason
    adm.running.add("robot-3")  # a second process with a running robot's name
    w = _ask(adm, name="robot-3")
    assert not w.accepted and "already running" in w.reason
    assert m.decoder(m.Welcome).decode(adm.reply(b"not json")).reason.startswith("its Hello is not valid")
    assert "robot-9" not in adm.members and "robot-3" not in adm.members


def test_an_empty_query_is_a_ping():
    w = m.decoder(m.Welcome).decode(_admission().reply(b""))
    assert w.accepted and w.scenario == {}
