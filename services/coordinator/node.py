"""The lock-step clock: admits every participant, ticks step by step, names the late, ends the run.

Joining: each participant asks the `join` queryable with a Hello (protocol version, name, and for a robot its
controller with its payload and telemetry schemas) and gets a Welcome with the scenario, or a one-line refusal
naming both protocol versions. Once every participant has joined and holds its liveliness token, the
coordinator publishes Start (who runs what) and Tick(0).

Tick k goes out only after EnvDone(k - 1) (and, with `clock.real_time` F > 0, not before k dt / F seconds of wall
time from the start; a step that cannot keep that pace is a diagnostic, at most one a second). Each step has a
wall-clock deadline (`clock.deadline`; the first step's grows with the team, as every participant's first
messages are routed then): when it passes, the coordinator asks the environment whose command is missing and
names them; a robot still silent after a further `clock.grace` seconds (a frozen process), or whose liveliness
token disappears (a dead one, noticed within milliseconds), is lost. Then the policy decides:
  heal  - the chain closes over the gap: Topology(step = k + 1, ids without the lost robot) goes to everyone,
          robot i - 1 and robot i + 1 become neighbours, an end robot's neighbour becomes a boundary robot;
  abort - the run stops with a message naming the robot, the step and the time.
Losing the environment or the recorder ends the run at once.

One job a class: `Admission` answers the join queryable, `LockStep` runs the steps, `Pacer` keeps real time,
`Deadlines` waits for each step and names the late, `Team` holds who the run waits for and heals the chain.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import msgspec

from schemas import messages as m
from schemas.keys import COORDINATOR, Keys, participants, robot_id
from schemas.scenario import Scenario
from schemas.validate import decode
from services.bus import BusParams, Node
from services.coordinator import ABORT, HEAL, POLICIES
from services.errors import EXIT_FAILED
from services.node import ENDINGS, JOIN_WAIT_S, Reporter, handle_signals

ALIVE = "@alive"
FIRST_STEP_S_PER_ROBOT = 0.05  # the first step's deadline: clock.deadline plus this per robot
STATUS_WAIT_S = 3.0            # how long the environment has to say whose command it waits for
PACE_REPORT_S = 1.0            # real time: at most one "cannot keep pace" diagnostic per this many seconds
LATE_FRACTION = 0.5           # real time: a step that starts this much of its period after its slot is late


@dataclass(frozen=True)
class Outcome:
    ok: bool
    steps_done: int
    reason: str


class RunFailedError(Exception):
    """The run cannot go on; the message names who and when."""


def awaited_tokens(keys: Keys, ids: list[int], recorder: bool = True) -> set[str]:
    """The liveliness tokens the run waits for."""
    want = {keys.alive("env")} | {keys.alive("robot", i) for i in ids}
    return want | ({keys.alive("recorder")} if recorder else set())


class Admission:
    """The `join` queryable: checks each Hello (the protocol, a name of this run, not one already running) and
    remembers what each participant runs."""

    def __init__(self, sc: Scenario, rep: Reporter) -> None:
        self.rep = rep
        self.scenario = msgspec.to_builtins(sc)
        self.names = set(participants(sc.robots.ids)) - {COORDINATOR}  # who may join
        self.members: dict[str, m.Member] = {}
        self.running: set[str] = set()  # names whose liveliness token is up (the clock keeps it)

    def _refuse(self, why: str) -> bytes:
        self.rep.log.warning("refused a participant: %s", why)
        return m.encode(m.Welcome(protocol=m.PROTOCOL, accepted=False, reason=why))

    def reply(self, data: bytes) -> bytes:
        if not data:  # a ping (a participant flushing its last messages)
            return m.encode(m.Welcome(protocol=m.PROTOCOL, accepted=True))
        try:
            hello = msgspec.json.decode(data, type=m.Hello)
        except msgspec.MsgspecError as e:
            proto = _protocol_of(data)
            return self._refuse(f"it speaks protocol {proto}, this run speaks {m.PROTOCOL}"
                                if proto not in (None, m.PROTOCOL) else f"its Hello is not valid ({e})")
        if hello.protocol != m.PROTOCOL:
            return self._refuse(f"{hello.name} speaks protocol {hello.protocol}, this run speaks {m.PROTOCOL}")
        if hello.name not in self.names:
            return self._refuse(f"{hello.name!r} is not a participant of this run (robots 1..{len(self.names) - 2}, "
                                "env, recorder)")
        if hello.name in self.running:
            return self._refuse(f"{hello.name} is already running (its liveliness token is up): a second process "
                                "with its name?")
        self.members[hello.name] = m.Member(name=hello.name, controller=hello.controller,
                                            payload_kind=hello.payload_kind, payload_schema=hello.payload_schema,
                                            telemetry_schema=hello.telemetry_schema)
        return m.encode(m.Welcome(protocol=m.PROTOCOL, accepted=True, scenario=self.scenario))


def _protocol_of(data: bytes) -> int | None:
    try:
        obj = msgspec.json.decode(data)
    except msgspec.DecodeError:
        return None
    return obj.get("protocol") if isinstance(obj, dict) and isinstance(obj.get("protocol"), int) else None


def run(sc: Scenario, params: BusParams, prefix: str = "plume", startup_timeout: float = JOIN_WAIT_S,
        recorder: bool = True, on_robot_loss: str = HEAL) -> int:
    keys = Keys(prefix)
    with Node(params) as node:
        handle_signals(node)
        rep = Reporter(node, keys, "coordinator")
        admission = Admission(sc, rep)
        node.serve(keys("join"), admission.reply, m.schema_name(m.Welcome))
        node.listen(keys.inbox("clock"), keys.wake("clock"))
        node.subscribe(keys("stop"))
        node.watch_liveliness(keys.alive_all,
                              lambda k, alive: node.post(ALIVE, f"{int(alive)}{k}".encode()))
        node.token(keys.alive("coordinator"))
        clock = LockStep(node, keys, rep, sc, admission, recorder, on_robot_loss)
        out = clock.run(startup_timeout)
        node.put(keys("stop"), m.encode(m.Stop(step=out.steps_done, t=clock.t(out.steps_done), reason=out.reason,
                                               ok=out.ok)), m.schema_name(m.Stop))
        rep.log.info(("finished: " if out.ok else "run stopped: ") + out.reason)
        rep.publish_stats()
    return 0 if out.ok else EXIT_FAILED


class LockStep:
    """The clock's one job: once every participant has joined, Start, then Tick(k) after EnvDone(k - 1), each
    step paced (`Pacer`) and waited for under its deadline (`Deadlines`), over the team in force (`Team`)."""

    def __init__(self, node: Node, keys: Keys, rep: Reporter, sc: Scenario, admission: Admission,
                 recorder: bool, on_robot_loss: str = HEAL) -> None:
        self.node, self.keys, self.rep, self.sc = node, keys, rep, sc
        self.team = Team(node, keys, rep, sc, admission, recorder, on_robot_loss)
        self.pacer = Pacer(sc, rep)
        self.deadlines = Deadlines(node, keys, rep, sc, self.team)
        self.tick = node.publisher(keys("tick"), m.schema_name(m.Tick))

    def t(self, k: int) -> float:
        return self.sc.clock.time_of(k)

    def run(self, startup_timeout: float) -> Outcome:
        try:
            self.wait_for_all(startup_timeout)
        except RunFailedError as e:
            return Outcome(False, 0, str(e))
        self.node.put(self.keys("start"), m.encode(m.Start(step=0, t=self.t(0), protocol=m.PROTOCOL,
                                                           members=self.team.members())), m.schema_name(m.Start))
        self.rep.log.info("all %d participants joined; running %d steps", len(self.team.want), self.sc.clock.steps)
        self.rep.ready()
        k, t0 = 0, time.monotonic()
        try:
            for k in range(self.sc.clock.steps + 1):
                self.pacer.pace(k, t0)
                self.tick.put(m.encode(m.Tick(step=k, t=self.t(k))))
                self.deadlines.wait_step(k)
        except RunFailedError as e:
            self.rep.diag(k, self.t(k), "error", "run stopped", str(e))
            return Outcome(False, k, str(e))
        self.pacer.report(k)
        return Outcome(True, self.sc.clock.steps, "all steps done")

    def wait_for_all(self, timeout: float) -> None:
        team = self.team
        end = time.monotonic() + timeout
        while team.joined() != team.want:
            ev = self.node.recv(max(0.0, min(1.0, end - time.monotonic())))
            if ev is None:
                if time.monotonic() >= end:
                    missing = ", ".join(sorted(team.name(k) for k in team.want - team.joined()))
                    raise RunFailedError(f"participants did not join within {timeout:.0f} s: {missing}")
                continue
            key, data = ev
            if key in ENDINGS:
                raise RunFailedError(ENDINGS[key])
            if key == ALIVE:
                team.on_token(data[1:].decode(), data[:1] == b"1")


class Team:
    """Who the run waits for (the participants' liveliness tokens) and the robots' chain in force; a robot lost
    heals the chain over it, or ends the run, by the policy."""

    def __init__(self, node: Node, keys: Keys, rep: Reporter, sc: Scenario, admission: Admission,
                 recorder: bool, policy: str = HEAL) -> None:
        if policy not in POLICIES:
            raise ValueError(f"on_robot_loss must be one of {POLICIES}")
        self.node, self.keys, self.rep, self.sc, self.admission = node, keys, rep, sc, admission
        self.policy = policy
        self.ids = list(sc.robots.ids)
        self.want = awaited_tokens(keys, self.ids, recorder)
        self.alive: set[str] = set()
        self.epoch = 0

    def name(self, key: str) -> str:
        return self.keys.participant_of(key)

    def joined(self) -> set[str]:
        return {k for k in self.want if k in self.alive and self.name(k) in self.admission.members}

    def members(self) -> list[m.Member]:
        """What each participant said in its Hello, in the order of their tokens: the Start's members."""
        return [self.admission.members[self.name(k)] for k in sorted(self.want) if self.name(k) in
                self.admission.members]

    def on_token(self, key: str, alive: bool) -> None:
        (self.alive.add if alive else self.alive.discard)(key)
        (self.admission.running.add if alive else self.admission.running.discard)(self.name(key))

    def on_liveliness(self, k: int, key: str, alive: bool) -> None:
        self.on_token(key, alive)
        if alive:
            return
        t = self.sc.clock.time_of(k)
        if key == self.keys.alive("env"):
            raise RunFailedError(f"the environment was lost at step {k} (t = {t:.2f} s)")
        if key == self.keys.alive("recorder"):
            raise RunFailedError(f"the recorder was lost at step {k} (t = {t:.2f} s)")
        rid = robot_id(self.name(key))
        if rid is not None and rid in self.ids:
            self.lose(k, [rid], "its process ended (liveliness token gone)")

    def lose(self, k: int, robots: list[int], why: str) -> None:
        t = self.sc.clock.time_of
        names = ", ".join(f"robot {r}" for r in robots)
        what = f"{names} lost at step {k} (t = {t(k):.2f} s): {why}"
        if self.policy == ABORT:
            raise RunFailedError(what)
        self.ids = [i for i in self.ids if i not in robots]
        self.want -= {self.keys.alive("robot", r) for r in robots}
        if not self.ids:
            raise RunFailedError(what + "; no robot is left")
        self.epoch += 1
        self.rep.diag(k, t(k), "warning", "robot lost", f"{what}; the chain heals to {len(self.ids)} robots")
        self.node.put(self.keys("topology"), m.encode(m.Topology(step=k + 1, t=t(k + 1), ids=list(self.ids),
                                                                 epoch=self.epoch, lost=list(robots))),
                      m.schema_name(m.Topology))


class Pacer:
    """Real time (`clock.real_time` F > 0): Tick(k) not before k dt / F seconds after Tick(0); a step that starts
    more than LATE_FRACTION of a period after its slot is counted late, and said in a diagnostic (at most one a
    second)."""

    def __init__(self, sc: Scenario, rep: Reporter) -> None:
        self.sc, self.rep = sc, rep
        self._paced_at = -PACE_REPORT_S
        self._late_steps = 0

    def pace(self, k: int, t0: float) -> None:
        factor = self.sc.clock.real_time
        if factor <= 0.0:
            return
        period = self.sc.clock.dt / factor
        slot = t0 + k * period
        now = time.monotonic()
        if now <= slot:
            time.sleep(slot - now)
            return
        if k == 0 or now - slot <= LATE_FRACTION * period:  # step 0 defines the slots; jitter is not lateness
            return
        self._late_steps += 1
        if now - self._paced_at >= PACE_REPORT_S:
            self._paced_at = now
            self.rep.diag(k, self.sc.clock.time_of(k), "warning", "cannot keep real time",
                          f"step {k} starts {1e3 * (now - slot):.0f} ms after its slot at real-time factor "
                          f"{factor:g} ({self._late_steps} late so far)")

    def report(self, k: int) -> None:
        """At the end of a run: how many steps started late, if any did."""
        if self._late_steps:
            self.rep.diag(k, self.sc.clock.time_of(k), "warning", "real time not kept",
                          f"{self._late_steps} of {self.sc.clock.steps + 1} steps started more than "
                          f"{LATE_FRACTION:.0%} of a step after their wall-clock slot")


@dataclass(frozen=True)
class Late:
    reason: str
    robots: list[int]


class Deadlines:
    """Each step's wall-clock deadline: wait for EnvDone(k); at the deadline name who is late (the environment
    says whose commands it waits for), after the grace lose them (`Team.lose`)."""

    def __init__(self, node: Node, keys: Keys, rep: Reporter, sc: Scenario, team: Team) -> None:
        self.node, self.keys, self.rep, self.sc, self.team = node, keys, rep, sc, team

    def t(self, k: int) -> float:
        return self.sc.clock.time_of(k)

    def deadline_s(self, k: int) -> float:
        c = self.sc.clock
        return c.deadline + (FIRST_STEP_S_PER_ROBOT * len(self.team.ids) if k == 0 else 0.0)

    def wait_step(self, k: int) -> None:
        """Return when EnvDone(k) arrives, healing over lost robots on the way; RunFailedError if it cannot go on."""
        deadline = time.monotonic() + self.deadline_s(k)
        named = False
        while True:
            ev = self.node.recv(max(0.0, deadline - time.monotonic()))
            if ev is None:
                if time.monotonic() < deadline:
                    continue
                late = self.late(k)
                if not named:  # first the deadline: name who is late; then, after the grace, they are lost
                    self.rep.diag(k, self.t(k), "warning", "step deadline passed", late.reason)
                    named, deadline = True, time.monotonic() + self.sc.clock.grace
                    continue
                if not late.robots:
                    raise RunFailedError(late.reason) from None
                self.team.lose(k, late.robots, f"silent for {self.deadline_s(k) + self.sc.clock.grace:g} s")
                named, deadline = False, time.monotonic() + self.sc.clock.deadline
                continue
            key, data = ev
            if key in ENDINGS:
                raise RunFailedError(ENDINGS[key])
            if key == ALIVE:
                self.team.on_liveliness(k, data[1:].decode(), data[:1] == b"1")
                continue
            msg, why = decode(self.keys, key, data)
            if msg is None:
                self.rep.reject(k, self.t(k), key, why or "")
            elif isinstance(msg, m.EnvDone) and msg.step == k:
                return
            elif isinstance(msg, m.Stop):
                raise RunFailedError(f"stopped by another participant: {msg.reason}")

    def late(self, k: int) -> Late:
        """Who is late: the environment says which robots' commands it still waits for."""
        data = self.node.query(self.keys("status"), timeout=STATUS_WAIT_S)
        head = f"step {k} (t = {self.t(k):.2f} s) missed its {self.deadline_s(k):g} s deadline: "
        if not data:
            return Late(head + "the environment does not answer", [])
        try:
            status = m.decoder(m.EnvStatus).decode(data)
        except msgspec.MsgspecError as e:
            return Late(head + f"the environment's status reply is not valid ({e})", [])
        if status.step == k and status.missing:
            missing = [i for i in status.missing if i in self.team.ids]
            return Late(head + f"robots {missing} have not sent their command of step {k}", missing)
        if status.step is None:
            return Late(head + f"the environment waits for a tick (tick {k} has not reached it, or its "
                        f"EnvDone of step {k} has not reached us)", [])
        return Late(head + f"the environment has not finished step {k} (it is at step {status.step})", [])
