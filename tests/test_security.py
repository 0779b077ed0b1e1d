"""A real cell's router (common/bus/security.py) with real sessions: TLS, user/password, access control.

The test makes its own throwaway CA, router certificate and passwords (`make_cell`), starts the router
with the configuration a cell would use, and connects clients the way services do (BusSettings from
ZENOH_USER / ZENOH_PASSWORD_FILE / ZENOH_TLS_ROOT_CA)."""

from __future__ import annotations

import json
import threading
import time

import pytest
from conftest import until

from common.bus import keys
from common.bus.config import BusSettings, open_session
from common.bus.router import EmbeddedRouter, free_tcp_endpoint
from common.bus.security import make_cell, router_config


@pytest.fixture
def cell(tmp_path):
    port = int(free_tcp_endpoint().rsplit(":", 1)[1])
    c = make_cell(tmp_path / "cell", port=port)
    with EmbeddedRouter(config_file=c.router_config) as router:
        yield c, router.endpoints[0]


def _client(cell, endpoint, user=None, password=None, ca=True):
    if password is not None:
        (cell.folder / "given.password").write_text(password)
    s = BusSettings(connect=[endpoint], user=user, connect_retry_s=0,
                    password_file=(cell.folder / "given.password") if password is not None else
                    (cell.passwords[user] if user else None),
                    tls_root_ca=cell.ca if ca else None)
    return open_session(s)


def test_unauthenticated_and_wrong_clients_are_refused(cell):
    c, endpoint = cell
    for args in ({}, {"user": "actor", "password": "not-it"}, {"user": "learner", "ca": False},
                 {"user": "mallory", "password": "guess"}):
        with pytest.raises(ConnectionError, match="cannot reach the Zenoh router"):
            _client(c, endpoint, **args).close()
    with pytest.raises(ValueError, match="go together"):
        BusSettings(connect=[endpoint], user="actor").zenoh_config()


def test_only_the_learner_puts_weights_and_only_the_robot_actor_commands_the_robot(cell):
    c, endpoint = cell
    run = "cell"
    watcher = _client(c, endpoint, "recorder")
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on_sample(sample):
        with lock:
            got.append((str(sample.key_expr), sample.payload.to_bytes()))

    sub = watcher.declare_subscriber(keys.run_all(run), on_sample)
    protected = [keys.weights(run), keys.robot(run, "ur5e", "command"), keys.acks(run, "actor", "a")]
    allowed = [keys.transitions(run, "actor", "a"), keys.robot(run, "ur5e", "stop")]

    def arrived(key: str, payload: bytes) -> bool:
        with lock:
            return (key, payload) in got

    warm = _client(c, endpoint, "actor")  # the watcher's subscription has reached the router once this lands
    until(lambda: warm.put(allowed[0], b"warm-up") or arrived(allowed[0], b"warm-up"), 20, "the watcher's subscription")
    warm.close()
    for user in ("actor", "gateway", "learner", "robot-actor"):
        s = _client(c, endpoint, user)
        for key in protected + allowed:
            s.put(key, user.encode())
        # one session's puts reach the watcher in order: once its last allowed put is there, every
        # protected put before it has come or been denied
        until(lambda: all(arrived(k, user.encode()) for k in allowed), 20, f"{user}'s allowed puts")  # noqa: B023
        s.close()
    sub.undeclare()
    senders: dict[str, set[str]] = {}
    for key, payload in got:
        if payload != b"warm-up":
            senders.setdefault(key, set()).add(payload.decode())
    assert senders[keys.weights(run)] == {"learner"}
    assert senders[keys.acks(run, "actor", "a")] == {"learner"}
    assert senders[keys.robot(run, "ur5e", "command")] == {"robot-actor"}
    for key in allowed:
        assert senders[key] == {"actor", "gateway", "learner", "robot-actor"}

    # weights/latest: only the learner's answer reaches a querier
    learner, mallory = _client(c, endpoint, "learner"), _client(c, endpoint, "actor")
    key = keys.weights_latest(run)
    q1 = learner.declare_queryable(key, lambda q: q.reply(key, b"real"))
    q2 = mallory.declare_queryable(key, lambda q: q.reply(key, b"fake"))
    time.sleep(0.5)
    answers = [r.ok.payload.to_bytes() for r in watcher.get(key, timeout=2.0) if r.ok is not None]
    assert answers == [b"real"]
    for x in (q1, q2):
        x.undeclare()
    for s in (learner, mallory, watcher):
        s.close()


def test_the_router_configuration_refuses_plain_tcp(tmp_path):
    with pytest.raises(ValueError, match="TLS only"):
        router_config(["tcp/0.0.0.0:7447"], tmp_path / "c.pem", tmp_path / "k.pem", tmp_path / "d.txt", ["a"])
    cell = make_cell(tmp_path / "c")
    config = json.loads(cell.router_config.read_text())
    assert config["access_control"]["default_permission"] == "deny"
    assert all(p.stat().st_mode & 0o077 == 0 for p in cell.passwords.values())  # passwords are 0600
    assert (cell.folder / "router.key").stat().st_mode & 0o077 == 0


def test_secure_init_writes_a_cell_once_and_never_over_it(tmp_path):
    import subprocess

    from conftest import PYTHON, REPO

    run = lambda: subprocess.run([PYTHON, "-m", "services.cli", "secure", "init", str(tmp_path / "cell"), "--json"],  # noqa: E731
                                 cwd=REPO, capture_output=True, text=True, timeout=60)
    first = run()
    assert first.returncode == 0, first.stderr
    out = json.loads(first.stdout.strip().splitlines()[-1])
    assert out["env"]["robot-actor"]["ZENOH_USER"] == "robot-actor"
    before = (tmp_path / "cell" / "router.key").read_bytes()
    second = run()
    assert second.returncode == 2 and "never overwritten" in second.stderr
    assert (tmp_path / "cell" / "router.key").read_bytes() == before


def test_only_the_gateway_answers_for_the_robot_and_only_perception_for_the_cloth(cell):
    """Forged results, states, leases and detections: what a compromised worker could send to move the
    arm on a lie never reaches the robot actor; the real services' answers do. Each forgery is sent
    first, the genuine message after it: once the genuine one has arrived, the forgery would have too."""
    c, endpoint = cell
    run = "cell"
    actor = _client(c, endpoint, "robot-actor")
    got: list[tuple[str, bytes]] = []
    sub = actor.declare_subscriber(keys.run_all(run), lambda s: got.append((str(s.key_expr), s.payload.to_bytes())))
    sessions = {u: _client(c, endpoint, u) for u in ("actor", "gateway", "perception")}
    ready = keys.robot(run, "ur5e", "stop")  # anyone may put it: the subscription is matched once it arrives
    until(lambda: sessions["gateway"].put(ready, b"ready") or (ready, b"ready") in got, 10, "the actor's subscription")
    owner = {keys.robot(run, "ur5e", "result"): "gateway", keys.robot(run, "ur5e", "state"): "gateway",
             keys.perception_state(run, "top"): "perception"}
    for key in owner:
        sessions["actor"].put(key, b"actor")
        sessions["gateway"].put(key, b"gateway")
        sessions["perception"].put(key, b"perception")
    until(lambda: all((k, who.encode()) in got for k, who in owner.items()), 10, "every owner's message")
    senders: dict[str, set[str]] = {}
    for key, payload in got:
        senders.setdefault(key, set()).add(payload.decode())
    for key, who in owner.items():
        assert senders[key] == {who}, (key, senders[key])
    # queryables: the lease only from the gateway, detect only from perception
    lease, detect = keys.robot(run, "ur5e", "lease"), keys.perception_detect(run, "top")
    served = [sessions[u].declare_queryable(k, lambda q, k=k, u=u: q.reply(k, u.encode()))
              for u in ("actor", "gateway", "perception") for k in (lease, detect)]
    for key, who in ((lease, b"gateway"), (detect, b"perception")):
        answers: list[bytes] = []

        def answered(key=key, who=who, answers=answers) -> bool:
            answers[:] = [r.ok.payload.to_bytes() for r in actor.get(key, timeout=2.0) if r.ok is not None]
            return who in answers

        until(answered, 10, f"{who.decode()}'s answer on {key}")
        assert answers == [who], (key, answers)
    for q in served:
        q.undeclare()
    sub.undeclare()
    for s in [actor, *sessions.values()]:
        s.close()


def test_hgcr_router_runs_a_cells_configuration(tmp_path):
    """`hgcr router --config cell/router.json5`: the project's router with the cell's TLS, users and access
    control, as a process of its own."""
    import subprocess

    from conftest import PYTHON, REPO

    c = make_cell(tmp_path / "cell", port=int(free_tcp_endpoint().rsplit(":", 1)[1]))
    endpoint = json.loads(c.router_config.read_text())["listen"]["endpoints"][0]
    proc = subprocess.Popen([PYTHON, "-m", "services.cli", "router", "--config", str(c.router_config)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                learner = _client(c, endpoint, "learner")
                break
            except ConnectionError:
                assert time.monotonic() < deadline and proc.poll() is None, proc.stderr.read() if proc.poll() else ""
                time.sleep(0.3)
        key = keys.weights_latest("cell")
        q = learner.declare_queryable(key, lambda query: query.reply(key, b"real"))
        reader = _client(c, endpoint, "actor")
        until(lambda: [r.ok.payload.to_bytes() for r in reader.get(key, timeout=2.0) if r.ok is not None] == [b"real"],
              10, "the learner's answer through the router")
        with pytest.raises(ConnectionError):
            _client(c, endpoint, "mallory", password="guess").close()
        q.undeclare()
        for s in (learner, reader):
            s.close()
    finally:
        proc.terminate()
        proc.communicate(timeout=30)
    assert proc.returncode in (0, -15)


def test_only_the_robot_actor_may_declare_a_commander_so_only_it_gets_the_lease(cell):
    """A commander's token (workers/robot/*) is what the gateway's lease is given to: a forged one from
    another user never appears, a worker's own kind does."""
    from common.bus.liveliness import PresenceWatcher, declare_presence

    c, endpoint = cell
    run = "cell"
    observer = _client(c, endpoint, "recorder")
    watcher = PresenceWatcher(observer, run)
    mallory, actor, robot = (_client(c, endpoint, u) for u in ("actor", "actor", "robot-actor"))
    tokens = [declare_presence(mallory, run, "robot", "forged"), declare_presence(actor, run, "actor", "a-0"),
              declare_presence(robot, run, "robot", "robot-0")]
    # the forged token was declared first: by the time the later ones are seen, it would be too
    assert watcher.wait_for(lambda alive: {"actor/a-0", "robot/robot-0"} <= alive, 10)
    assert "robot/forged" not in watcher.alive
    del tokens
    watcher.close()
    for s in (observer, mallory, actor, robot):
        s.close()
