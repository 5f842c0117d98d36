"""Access control: each process may publish only on its own keys, and no one else gets in.

The policy is checked as data (which keys each user may put, subscribe, query, declare), then on real
processes: during a run, a session holding robot 3's credentials tries to command robot 5, to tick the clock,
to publish sensor readings and to read robot 5's sensors. Nothing reaches anyone (the recorder, which may
receive everything, has none of it and the ground truth equals a clean reference), and the router's log
names every attempt. Sessions without credentials or with a wrong password are refused; TLS on loopback;
--insecure says so. Every run uses a free port and a timeout, and kills whatever it started.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import stat
import subprocess
import sys
import time

import pytest
import zenoh

from recordings.mcap_io import read_recording
from schemas import messages as m
from schemas import scenario as scn
from schemas.keys import Keys, participants
from services import acl
from services.bus import BusParams, Node, free_port
from services.errors import BusError
from services.reference.sim import simulate
from tests.conftest import kill_run

UP = [sys.executable, "-c", "from services.orchestrator.up import main; raise SystemExit(main())"]
K = Keys()
IDS = [1, 2, 3, 4, 5]
MARK = 4242.4242  # in every forged message: it must appear nowhere in the recording
REFUSED_S = 10.0  # spec: a session the router refuses fails within zenoh's open timeout (10 s), never hangs
REFUSED_REGRESSION_S = 1.0  # measured 0.002-0.07 s per refusal (no credentials, a wrong password, an unknown
# user, a router the CA did not sign), the slowest during a run at load average ~100 on 2 cores. A wall-clock time
# on a shared machine: the bound catches a refusal that waits (a timeout, a retry loop), not a 2x slower one


def to(sender: int, receiver: int) -> str:
    """What `sender` puts for its neighbour `receiver` (the receiver's inbox)."""
    return K("neighbour", i=receiver, j=sender)


# -- the policy as data -------------------------------------------------------------------------------------

def _may(user: str, message: str, flow: str, key: str, ids=IDS) -> bool:
    """Whether the router's policy lets `user` do `message` (a zenoh ACL message kind) in `flow` on `key`."""
    policy = acl.router_acl(K.prefix, ids)
    subjects = {s["id"] for s in policy["subjects"] if user in s["usernames"]}
    rule_ids = {r for p in policy["policies"] if subjects & set(p["subjects"]) for r in p["rules"]}
    assert all(r["permission"] == "allow" for r in policy["rules"]), "deny rules would change the evaluation"
    return any(message in r["messages"] and flow in r["flows"] and
               any(zenoh.KeyExpr(ke).includes(zenoh.KeyExpr(key)) for ke in r["key_exprs"])
               for r in policy["rules"] if r["id"] in rule_ids)


def puts(user: str, key: str) -> bool:
    return _may(user, "put", "ingress", key)


def subscribes(user: str, key: str) -> bool:
    """Both halves: it may declare the subscriber, and the router delivers it the samples."""
    sub = _may(user, "declare_subscriber", "ingress", key)
    if "*" not in key:
        assert sub == _may(user, "put", "egress", key), key
    return sub


def test_default_deny_one_user_per_process():
    policy = acl.router_acl(K.prefix, IDS)
    assert policy["enabled"] and policy["default_permission"] == "deny"
    assert sorted(u for s in policy["subjects"] for u in s["usernames"]) == sorted(participants(IDS))
    assert not puts("intruder", K("diagnostics")) and not subscribes("intruder", K.everything)


def test_a_robot_puts_only_its_command_its_messages_and_its_reports():
    for key in (K("cmd", i=3), to(3, 2), to(3, 4), K("diagnostics"), K("stats", name="robot-3")):
        assert puts("robot-3", key), key
    forbidden = (K("cmd", i=5), K("tick"), K("start"), K("topology"), K("stop"), K("sensors", i=3),
                 K("sensors", i=5), K("truth"), K("field"), K("flow"), K("done"), to(5, 3), to(5, 4),
                 K.wake("robot", 5), K.wake("env"), K("stats", name="robot-5"), K("stats", name="env"),
                 "other/robot/3/in/from/3", "other/env/in/cmd/3")
    for key in forbidden:
        assert not puts("robot-3", key), key


def test_a_robot_speaks_only_as_itself_with_one_key_expression_whatever_the_team():
    """docs/faults.md, "Access control": robot i may put `robot/*/in/from/i`, its messages to any robot, and
    only as itself. One key expression a robot, so that the policy grows as N (as N - 1 expressions a robot, N^2
    in all, it took the router 12.7 s to load at 1000 robots)."""
    assert puts("robot-3", to(3, 6)) and puts("robot-3", to(3, 3))  # the receivers' subscriptions decide who hears
    assert not any(puts("robot-3", to(j, 3)) for j in (1, 2, 4, 5, 6)), "robot 3 speaks as another robot"
    size = {n: len(json.dumps(acl.router_acl(K.prefix, list(range(1, n + 1))))) for n in (10, 100)}
    assert size[100] < 9 * size[10], f"the policy grows faster than the team: {size}"  # 7.8x; N^2: about 80x


def test_after_a_heal_any_two_robots_may_talk_and_receivers_enforce_the_chain():
    """The policy is fixed at start; losses can make any pair neighbours (i-1, i+1; the boundary link)."""
    for i in IDS:
        assert all(puts(f"robot-{i}", to(i, j)) for j in IDS if j != i)
        assert all(subscribes(f"robot-{j}", to(i, j)) for j in IDS if j != i)
        assert not any(puts(f"robot-{i}", to(j, k)) for j in IDS for k in IDS if j != i), "robot i speaks as j"
    assert not subscribes("robot-4", to(5, 3)), "robot 4 must not read what robot 5 tells robot 3"


def test_a_robot_subscribes_only_its_inbox_and_the_clock():
    for key in (K("sensors", i=3), to(2, 3), to(4, 3), K.inbox("robot", 3), K("topology"), K("stop")):
        assert subscribes("robot-3", key), key
    for key in (K("sensors", i=5), K.inbox("robot", 5), to(3, 5), K.any("neighbour", i=5), K.any("sensors"),
                K("cmd", i=5), K.any("cmd"), K.inbox("env"), K("tick"), K("truth"), K("field"), K("flow"),
                K("start"), K.everything, K("diagnostics"), K.any("stats")):
        assert not subscribes("robot-3", key), key


def test_tokens_queries_and_queryables():
    assert _may("robot-3", "liveliness_token", "ingress", K.alive("robot", 3))
    assert not _may("robot-3", "liveliness_token", "ingress", K.alive("robot", 5))
    assert not _may("robot-3", "liveliness_token", "ingress", K.alive("env"))
    for user in ("env", "recorder", "robot-3"):  # they join (Hello -> Welcome with the scenario)
        assert _may(user, "query", "ingress", K("join")) and _may(user, "reply", "egress", K("join"))
        assert not _may(user, "query", "ingress", K("status"))  # only the coordinator asks the environment
    for user in ("env", "recorder", "robot-3", "coordinator"):  # every process's last round trip, to the router
        assert _may(user, "query", "ingress", K("flush")) and _may(user, "reply", "egress", K("flush"))
        assert not _may(user, "declare_queryable", "ingress", K("flush"))  # plume-up's router serves it
    assert _may("coordinator", "declare_queryable", "ingress", K("join"))
    assert _may("coordinator", "reply", "ingress", K("join"))
    assert _may("env", "declare_queryable", "ingress", K("status")) and _may("env", "reply", "ingress", K("status"))
    for user in ("robot-3", "recorder"):
        for key in (K("join"), K("status")):
            assert not _may(user, "declare_queryable", "ingress", key), (user, key)
            assert not _may(user, "reply", "ingress", key), (user, key)
    assert _may("coordinator", "declare_liveliness_subscriber", "ingress", K.alive_all)
    assert _may("coordinator", "liveliness_token", "egress", K.alive("robot", 5))
    assert not _may("robot-3", "liveliness_token", "egress", K.alive("robot", 5))


@pytest.mark.parametrize(("user", "may", "may_not"), [
    ("env", [K("truth"), K("field"), K("flow"), K("done"), K("sensors", i=1), K("sensors", i=5), K("diagnostics"),
             K("stats", name="env")],
     [K("cmd", i=1), K("tick"), K("start"), K("stop"), K("topology"), to(1, 2), K.wake("robot", 1),
      K("stats", name="coordinator")]),
    ("coordinator", [K("tick"), K("start"), K("topology"), K("stop"), K("diagnostics"), K("stats", name="coordinator")],
     [K("sensors", i=1), K("truth"), K("cmd", i=1), K("done"), to(1, 2), K("stats", name="env")]),
    ("recorder", [K("stop"), K("diagnostics"), K("stats", name="recorder")],
     [K("tick"), K("start"), K("truth"), K("cmd", i=1), K("sensors", i=1), K("done"), to(1, 2)]),
])
def test_each_service_puts_only_its_keys(user, may, may_not):
    assert all(puts(user, k) for k in may), [k for k in may if not puts(user, k)]
    assert not any(puts(user, k) for k in may_not), [k for k in may_not if puts(user, k)]


def test_only_the_recorder_receives_everything():
    assert subscribes("recorder", K.everything)
    assert subscribes("env", K.any("cmd")) and not subscribes("coordinator", K.any("cmd"))  # it asks env/status
    assert subscribes("env", K.inbox("env")) and subscribes("env", K("tick"))
    assert not any(subscribes(u, K.everything) for u in participants(IDS) if u != "recorder")
    assert not subscribes("env", K("sensors", i=1)) and not subscribes("coordinator", K("truth"))
    assert not subscribes("env", K.inbox("clock")) and not subscribes("coordinator", K.inbox("env"))
    assert subscribes("coordinator", K("done")) and subscribes("coordinator", K.inbox("clock"))
    assert _may("coordinator", "query", "ingress", K("status"))


def test_credentials_are_private_to_the_run(tmp_path):
    ca = tmp_path / "ca.pem"
    ca.write_bytes(b"-----BEGIN CERTIFICATE-----\nnot checked here\n-----END CERTIFICATE-----\n")
    d = tmp_path / "run.credentials"
    tls = acl.Tls(tmp_path / "cert.pem", tmp_path / "key.pem", ca)
    with acl.run_access(d, "plume", [1, 2], tls=tls) as access:
        assert stat.S_IMODE(d.stat().st_mode) == 0o700
        assert all(stat.S_IMODE(f.stat().st_mode) == 0o600 for f in d.iterdir())
        users = dict(line.split(":") for line in (d / acl.USERS_FILE).read_text().splitlines())
        assert sorted(users) == sorted(participants([1, 2])) and len(set(users.values())) == len(users)
        conf = json.loads(acl.config_file(d, "robot-2").read_text())["transport"]
        assert conf["auth"]["usrpwd"] == {"user": "robot-2", "password": users["robot-2"]}
        assert "root_ca_certificate_base64" in conf["link"]["tls"]
        assert acl.child_args(d, "env") == ["--config", str(acl.config_file(d, "env"))]
        assert dict(access.router)["transport/link/tls/listen_certificate"] == json.dumps(str(tls.cert))
    assert not d.exists()
    with acl.run_access(d, "plume", [1, 2], secure=False) as access:
        assert access.router == () and acl.child_args(d, "env") == ["--insecure"]
    assert not d.exists()


# -- real processes ------------------------------------------------------------------------------------------

def _start(args, env=None, stdout=subprocess.PIPE):
    return subprocess.Popen([*UP, *args, "--no-progress"], stdout=stdout, stderr=subprocess.PIPE,
                            text=True, start_new_session=True, env=env)




def _finish(p, timeout=90):
    try:
        out, err = p.communicate(timeout=timeout)
    finally:
        kill_run(p)
    return p.returncode, out, err


def _wait_joined(out, p, timeout=60):
    log, end = out.with_suffix(".log"), time.monotonic() + timeout
    while "participants joined" not in (log.read_text() if log.exists() else ""):
        assert p.poll() is None and time.monotonic() < end, "the run did not start"
        time.sleep(0.1)


def _refused(endpoint, config=None):
    t0 = time.monotonic()
    with pytest.raises(BusError):
        Node(BusParams(connect=(endpoint,), config_file=config)).close()
    return time.monotonic() - t0


def _forge(node, k):
    """Robot 5's command, a tick, and sensor readings, for step k: each would change the run if it arrived."""
    v = m.Vec2(MARK, MARK)
    node.put(K("cmd", i=5), m.encode(m.Command(step=k, t=MARK, id=5, tau=v, r=MARK, telemetry={"k4": MARK})),
             m.schema_name(m.Command))
    node.put(K("tick"), m.encode(m.Tick(step=k, t=MARK)), m.schema_name(m.Tick))
    for i in (3, 5):
        node.put(K("sensors", i=i), m.encode(m.Sensors(step=k, t=MARK, id=i, x=v, theta=0.0, c=MARK,
                                                       grad_c=m.Vec2(MARK, 0.0), laplacian_c=0.0,
                                                       v=m.Vec2(0.0, 0.0))), m.schema_name(m.Sensors))


def _reference_truth(robots: int, duration: float) -> list[bytes]:
    """/truth of the same run in one process (plume-sim's loop, in memory)."""
    sc = scn.load("puff")
    run = simulate(scn.with_overrides(sc, robots=robots, t_end=sc.clock.t_deploy + duration))
    return [raw for _, raw in run.collector.recording().truth_raw()]


def _summary_counts(stdout):
    found = re.search(r"messages +published (\d+), recorded (\d+)", stdout)
    assert found, stdout[-2000:]
    return int(found.group(1)), int(found.group(2))


@pytest.mark.slow
def test_robot_3_cannot_command_robot_5_tick_the_clock_forge_sensors_or_read_them(tmp_path):
    duration, steps = 2.0, 200
    endpoint, out = f"tcp/127.0.0.1:{free_port()}", tmp_path / "up.mcap"
    env = {**os.environ, "RUST_LOG": "zenoh::net::routing::interceptor=trace"}  # the router's log: on stdout
    log = tmp_path / "up.stdout"  # a file, not a pipe: the trace is far more than a pipe holds
    with open(log, "w") as f:
        p = _start(["--robots", "5", "--scenario", "puff", "--duration", str(duration), "--listen", endpoint,
                    "--out", str(out)], env=env, stdout=f)
    try:
        _wait_joined(out, p)
        creds = acl.credentials_dir(out)
        assert stat.S_IMODE(creds.stat().st_mode) == 0o700
        wrong = json.loads(acl.config_file(creds, "robot-3").read_text())
        wrong["transport"]["auth"]["usrpwd"]["password"] += "x"
        (tmp_path / "wrong.json5").write_text(json.dumps(wrong))
        wrong["transport"]["auth"]["usrpwd"]["user"] = "intruder"
        (tmp_path / "intruder.json5").write_text(json.dumps(wrong))
        for config in (None, tmp_path / "wrong.json5", tmp_path / "intruder.json5"):
            took = _refused(endpoint, config)
            assert took < REFUSED_S and took < REFUSED_REGRESSION_S, (config, took)
        as_robot_3 = BusParams(connect=(endpoint,), config_file=acl.config_file(creds, "robot-3"))
        with Node(as_robot_3) as reader, Node(as_robot_3) as thief:  # two sessions: one's own puts loop back to it
            reader.listen(K.wake("robot", 3), K.wake("robot", 3))  # an inbox of its own (it may read robot/3/in/**)
            reader.subscribe(K("sensors", i=5))  # each sample would come out of reader.recv
            zids = {str(reader.session.info.zid()), str(thief.session.info.zid())}
            time.sleep(0.2)
            for k in range(0, steps, 5):  # whichever step the run is at, some of these are for it
                _forge(thief, k)
            time.sleep(0.5)
            assert p.poll() is None, "the attack must happen during the run"
            attempts = thief.counts.published
            stolen = []
            while (ev := reader.recv(0.2)) is not None:
                stolen.append(ev[0])
        code, _, stderr = _finish(p)
    finally:
        kill_run(p)
    assert code == 0, stderr[-2000:]
    stdout = re.sub(r"\x1b\[[0-9;]*m", "", log.read_text())  # colours, if zenoh's log has any
    published, recorded = _summary_counts(stdout)
    assert published == recorded > 0
    assert stolen == [], "robot 3 read robot 5's sensors"
    rec = read_recording(out)
    assert rec.topics[K("cmd", i=5)] == steps and rec.topics[K("tick")] == steps + 1
    assert rec.topics[K("sensors", i=5)] == steps
    marks = [t for t in rec.topics for _, data in rec.raw(t) if str(MARK).encode() in data]
    assert marks == [], f"forged messages reached the recorder on {set(marks)}"
    assert [r for _, r in rec.truth_raw()] == _reference_truth(5, duration)
    # the router names the user on each key it refused (once, when the key is declared) ...
    for what in (f"Put (ingress) on {K('cmd', i=5)}", f"Put (ingress) on {K('tick')}",
                 f"Put (ingress) on {K('sensors', i=5)}",
                 f"Declare/Undeclare Subscriber (ingress) on {K('sensors', i=5)}"):
        assert re.search(rf"Username\(robot-3\).* is unauthorized to {re.escape(what)}$", stdout, re.M), what
    # ... and counts every refused message by the session's id; no legitimate process was ever refused
    denied = re.findall(r"Using cached result: (\S+) is unauthorized to (.+) on (\S+)$", stdout, re.M)
    assert {z for z, _, _ in denied} == zids, "a process of the run was refused something it needs"
    for key in (K("cmd", i=5), K("tick"), K("sensors", i=3), K("sensors", i=5)):
        assert sum(1 for _, what, k in denied if what == "Put (ingress)" and k == key) == attempts[key], key


@pytest.mark.slow
def test_a_message_to_a_robot_that_is_not_its_neighbour_passes_the_router_and_is_refused_by_the_receiver(tmp_path):
    """The policy lets robot 3 put robot/1/in/from/3 (a heal may make them neighbours); robot 1, whose neighbours
    are 2 and 5, refuses, counts and reports every one (as not a neighbour, or as of a step it is not at:
    the mailbox's reasons are tested with the garbage of test_faults.py), and the run is unchanged. The summary
    compares only the keys participants published, so this traffic shows as a recorded key that robot 3's
    own stats say it never published."""
    duration, steps = 2.0, 200
    endpoint, out = f"tcp/127.0.0.1:{free_port()}", tmp_path / "up.mcap"
    p = _start(["--robots", "5", "--scenario", "puff", "--duration", str(duration), "--listen", endpoint,
                "--out", str(out), "--json"])
    try:
        _wait_joined(out, p)
        with Node(BusParams(connect=(endpoint,), config_file=acl.config_file(acl.credentials_dir(out), "robot-3"))) \
                as thief:
            time.sleep(0.2)
            for k in range(0, steps, 5):
                payload = {"x_hat": {"x": MARK, "y": MARK}, "a_grad_c": {"x": 0.0, "y": 0.0}}
                thief.put(to(3, 1), m.encode(m.NeighbourMsg(step=k, t=MARK, sender=3, receiver=1,
                                                            kind="plume.PaperPayload", payload=payload)),
                          m.schema_name(m.NeighbourMsg))
            sent = thief.counts.published[to(3, 1)]
            time.sleep(0.5)
            assert p.poll() is None, "the attempt must happen during the run"
        code, stdout, stderr = _finish(p)
    finally:
        kill_run(p)
    assert code == 0, stderr[-2000:]
    summary = json.loads(stdout)
    assert summary["published"] == summary["recorded"]
    rec = read_recording(out)
    robot_1, robot_3 = (next(m.decoder(m.Stats).decode(d) for _, d in rec.raw(K("stats", name=f"robot-{i}")))
                        for i in (1, 3))
    assert rec.topics[to(3, 1)] == sent and to(3, 1) not in robot_3.published
    assert robot_1.dropped == {to(3, 1): sent}
    assert any(d.source == "robot-1" and d.detail.startswith(to(3, 1)) for d in rec.diagnostics())
    assert [r for _, r in rec.truth_raw()] == _reference_truth(5, duration)


def _openssl(*args, cwd):
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=30)


def _make_ca(d, name):
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-days", "1",
             "-subj", f"/CN={name}", "-keyout", f"{name}.key", "-out", f"{name}.pem", cwd=d)


def _make_certs(d):
    """A CA, a router certificate it signs for 127.0.0.1, and an unrelated CA."""
    if shutil.which("openssl") is None:
        pytest.skip("no openssl to make test certificates")
    _make_ca(d, "ca")
    _make_ca(d, "other-ca")
    _openssl("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-subj", "/CN=router",
             "-keyout", "router.key", "-out", "router.csr", cwd=d)
    (d / "ext.cnf").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\nextendedKeyUsage=serverAuth\n")
    _openssl("x509", "-req", "-in", "router.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-days", "1", "-extfile", "ext.cnf", "-out", "router.pem", cwd=d)
    return d / "router.pem", d / "router.key", d / "ca.pem"


@pytest.mark.slow
def test_tls_on_loopback_with_access_control(tmp_path):
    cert, key, ca = _make_certs(tmp_path)
    endpoint, out = f"tls/127.0.0.1:{free_port()}", tmp_path / "up.mcap"
    p = _start(["--robots", "2", "--scenario", "puff", "--duration", "2", "--tls", "--tls-cert", str(cert),
                "--tls-key", str(key), "--tls-ca", str(ca), "--listen", endpoint, "--out", str(out), "--json"])
    try:
        _wait_joined(out, p)
        good = json.loads(acl.config_file(acl.credentials_dir(out), "robot-1").read_text())
        with Node(BusParams(connect=(endpoint,), config_file=acl.config_file(acl.credentials_dir(out), "robot-1"))):
            pass  # the same file opens a session: TLS with the CA inline, and the credentials
        other = tmp_path / "other.json5"
        other.write_text(json.dumps(acl.client_config(**good["transport"]["auth"]["usrpwd"],
                                                      ca_pem=(tmp_path / "other-ca.pem").read_bytes())))
        took = _refused(endpoint, other)  # a router the client's CA did not sign must be refused
        assert took < REFUSED_S and took < REFUSED_REGRESSION_S, took
        code, stdout, stderr = _finish(p)
    finally:
        kill_run(p)
    assert code == 0, stderr[-2000:]
    summary = json.loads(stdout)
    assert summary["published"] == summary["recorded"] > 0
    assert f"--connect {endpoint}" in read_recording(out).metadata()["run"]["command"]


@pytest.mark.slow
def test_insecure_lets_anyone_in_and_says_so(tmp_path):
    endpoint, out = f"tcp/127.0.0.1:{free_port()}", tmp_path / "up.mcap"
    p = _start(["--robots", "2", "--scenario", "puff", "--duration", "1", "--insecure", "--listen", endpoint,
                "--out", str(out), "--json"])
    try:
        _wait_joined(out, p)
        with Node(BusParams(connect=(endpoint,))):
            pass  # no credentials needed
        code, stdout, stderr = _finish(p)
    finally:
        kill_run(p)
    assert code == 0, stderr[-2000:]
    assert acl.INSECURE_WARNING in stderr
    log = out.with_suffix(".log").read_text()  # every child's stderr: each says so (docs/faults.md, "Access control")
    assert log.count(acl.INSECURE_WARNING) >= 5, "recorder, coordinator, env and 2 robots each warn on stderr"
    assert "--insecure" in read_recording(out).metadata()["run"]["command"]
    assert json.loads(stdout)["published"] == json.loads(stdout)["recorded"]
