"""The deployment, executed: compose.yaml's stack in real containers (`make test-deploy`).

One stack goes through what a user does to it, in order (each step needs the one before): the default
topology for two minutes, lossless; more actors; an actor's and the learner's main process killed
(SIGKILL) and brought back by compose's restart policy; `down` and `up` again on the same volumes.
Figures go to ``$HGCR_DEPLOY_OUT/deploy.json`` (docs/deploy.md, "Containers, executed").
"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path
from typing import Any

import pytest
from conftest import until
from stack import REPO, Stack

# real containers for many minutes, and a container engine, which `make test` does not need: `make test-deploy` runs them
pytestmark = pytest.mark.skipif(os.environ.get("HGCR_TEST_DEPLOY") != "1",
                                reason="real containers: run by `make test-deploy` (HGCR_TEST_DEPLOY=1)")

RUN_S = float(os.environ.get("HGCR_DEPLOY_RUN_S", "120"))
OUT = Path(os.environ.get("HGCR_DEPLOY_OUT", "deploy-out"))
FIGURES: dict[str, Any] = {}
WORKERS = ("actor", "nmpc_demo", "evaluator")


def _save() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "deploy.json").write_text(json.dumps(FIGURES, indent=1) + "\n")


@pytest.fixture(scope="module")
def stack():
    s = Stack("hgcrtest")
    s.down()
    yield s
    _save()
    logs = OUT / "container-logs"
    logs.mkdir(parents=True, exist_ok=True)
    for c in s.containers():  # what each container said, kept for a failure's reader before `down` removes them
        (logs / f"{c['name']}.log").write_text(s.logs(c["name"]))
    s.down()


def _weights_reached(stack: Stack, service: str = "actor") -> list[str]:
    """Containers of ``service`` whose log says they act with the learner's weights."""
    return [c["name"] for c in stack.containers(service) if "starts with weights version" in stack.logs(c["name"])]


def _stop_in_order(stack: Stack) -> dict[str, float]:
    """Workers first (they flush what the learner has not acknowledged), then the learner, the recorder
    and the router, as `hgcr up` stops them; each stop's seconds."""
    took = {}
    for service in (*WORKERS, "learner", "recorder", "zenoh"):
        t0 = time.monotonic()
        # by container: podman-compose 1.6's `stop SERVICE` (and `down`) reach only the replicas the file
        # declares, not those --scale added
        names = [c["name"] for c in stack.containers(service) if c["state"] == "running"]
        if names:
            stack.cli("stop", "-t", "60", *names)
        took[service] = round(time.monotonic() - t0, 1)
    return took


def _per_key(verify: dict[str, Any]) -> dict[str, int]:
    return {k: v["count"] for k, v in verify["reliable"].items() if "/transitions/" in k}


def test_the_default_stack_runs_lossless(stack):
    t0 = time.monotonic()
    stack.compose("up", "-d")
    names = {c["service"] for c in stack.containers()}
    assert {"zenoh", "recorder", "learner", "actor", "nmpc_demo", "evaluator"} <= names, names
    assert len(stack.containers("actor")) == 2  # deploy.replicas
    router = stack.containers("zenoh")[0]["name"]
    until(lambda: stack.healthy(router), 120, "the router's healthcheck (hgcr ping) passes", every=3)
    FIGURES["engine"] = stack.engine.name
    until(lambda: len(_weights_reached(stack)) == 2, 600, "both actors act with the learner's weights", every=3)
    FIGURES["first_weights_s"] = round(time.monotonic() - t0, 1)
    time.sleep(RUN_S)  # the run's length, not a wait on a condition
    FIGURES["stop_s"] = _stop_in_order(stack)
    states = {c["name"]: (c["state"], c["exit"], c["restarts"]) for c in stack.containers()}
    assert all(code == 0 and not restarts for _, code, restarts in states.values()), states  # no crash loop
    sent = {r["key"]: r["transitions"] for w in ("actor", "nmpc_demo") for r in stack.results(w)}
    learner = stack.results("learner")[0]
    received = learner["received_per_sender"]
    check = stack.verify_logs()
    recorded = _per_key(check)
    FIGURES["default"] = {"run_s": RUN_S, "sent": sent, "received": received, "recorded": recorded,
                          "log_verdict": check["verdict"], "updates": learner["updates"],
                          "test_rewards": learner["test_rewards"]}
    assert check["ok"], check["verdict"]
    assert len(sent) == 3 and all(n > 0 for n in sent.values()), sent
    assert sent == received == recorded
    assert all(not m for m in learner["missing_per_sender"].values())
    assert learner["updates"] > 0 and learner["test_rewards"]


def test_more_actors_and_a_killed_actor_and_learner_lose_nothing(stack):
    logs_before = stack.log_files()
    stack.compose("up", "-d", "--scale", "actor=4")
    assert len(stack.containers("actor")) == 4
    until(lambda: len(_weights_reached(stack)) == 4, 600, "four actors act with the learner's weights", every=3)
    restarts: dict[str, float] = {}
    for service in ("actor", "learner"):
        victim = stack.containers(service)[0]["name"]
        before = stack.logs(victim).count("opening zenoh session")
        caught = stack.logs(victim).count("caught up")
        t0 = time.monotonic()
        # the main process killed from the host, as the OOM killer or a crash would (`kill` through the
        # engine is a user's stop, after which no restart policy restarts a container)
        os.kill(next(c["pid"] for c in stack.containers(service) if c["name"] == victim), signal.SIGKILL)
        until(lambda v=victim, b=before: stack.logs(v).count("opening zenoh session") > b
              and any(c["name"] == v and c["state"] == "running" for c in stack.containers()), 180,
              f"{victim} is restarted by compose's restart policy after SIGKILL")
        restarts[service] = round(time.monotonic() - t0, 1)
        if service == "actor":
            until(lambda v=victim: stack.logs(v).count("starts with weights version") >= 2, 300,
                  f"{victim} acts with the learner's weights again", every=2)
        else:
            until(lambda v=victim, b=caught: stack.logs(v).count("caught up") > b, 300,
                  "the restarted learner resumes from its checkpoint and catches up from the log", every=2)
        restarts[f"{service}_back_s"] = round(time.monotonic() - t0, 1)
    time.sleep(RUN_S / 2)  # the run's length after the kills
    FIGURES["restart_stop_s"] = _stop_in_order(stack)
    learner = stack.results("learner")[0]
    check = stack.verify_logs()
    recorded = _per_key(check)
    FIGURES["scaled_and_killed"] = {"restarts_s": restarts, "received": learner["received_per_sender"],
                                   "recorded": recorded, "replayed": learner.get("replayed_per_sender"),
                                   "log_verdict": check["verdict"], "logs_before": logs_before,
                                   "logs_after": stack.log_files()}
    assert check["ok"], check["verdict"]
    assert len([k for k in recorded if "/actor/" in k]) >= 4
    # the learner that was killed caught up from the recorder's files: it holds what the log holds
    assert learner["received_per_sender"] == recorded
    assert set(logs_before) <= set(stack.log_files())


def test_down_then_up_keeps_the_earlier_logs(stack):
    before = stack.log_files()
    stack.compose("down", "-t", "60")
    stack.compose("up", "-d")
    until(lambda: _weights_reached(stack), 600, "an actor acts with the learner's weights after down and up", every=3)
    after = stack.log_files()
    FIGURES["down_up"] = {"logs_before": len(before), "logs_after": len(after)}
    assert set(before) < set(after)
    # the router goes first; every service must then stop by itself within the grace compose.yaml
    # gives it (stop_grace_period, else compose's 10 s), not be SIGKILLed at its end (exit 137)
    import yaml

    grace = {name: float(str(svc.get("stop_grace_period", "10s")).rstrip("s"))
             for name, svc in yaml.safe_load((REPO / "compose.yaml").read_text())["services"].items()}
    stack.cli("stop", "-t", "10", stack.containers("zenoh")[0]["name"])
    took = {}
    for service in (*WORKERS, "learner", "recorder"):
        for c in stack.containers(service):
            if c["state"] == "running":
                t0 = time.monotonic()
                stack.cli("stop", "-t", str(int(grace[service])), c["name"], timeout=120)
                took[c["name"]] = (round(time.monotonic() - t0, 1), grace[service])
    codes = {c["name"]: c["exit"] for c in stack.containers() if c["service"] != "zenoh"}
    FIGURES["stop_with_the_router_gone_s"] = took
    FIGURES["exit_codes_with_the_router_gone"] = codes
    assert took and all(t < g for t, g in took.values()), took
    assert 137 not in codes.values(), codes


def _snapshot() -> dict[str, Any]:
    """The live page's state (`/api/snapshot`) as the host's browser gets it, or {} while it does not answer."""
    import urllib.request

    try:
        with urllib.request.urlopen("http://127.0.0.1:8080/api/snapshot", timeout=5) as r:
            return json.loads(r.read())
    except (OSError, ValueError):
        return {}


def test_the_live_page_on_loopback_and_the_real_profiles_dry_run(stack):
    """`--profile ui` publishes the page on the host's loopback only; `--profile real` as written is the
    dry run: the simulated UR5e behind the gateway, perception from its camera on the bus, the robot
    actor folding with the learner's policy, its transitions reaching the learner like any actor's."""
    t0 = time.monotonic()
    stack.compose("--profile", "ui", "--profile", "real", "up", "-d")
    page = until(lambda: (s := _snapshot()) and any(p["service"] == "learner" and p["alive"]
                                                    for p in s.get("processes", [])) and s, 300,
                 "the live page answers on 127.0.0.1:8080 and lists a live learner", every=3)
    robot = until(lambda: [x for x in _snapshot().get("senders", []) if x["service"] == "robot"
                           and x["transitions"] > 0], 900,
                  "the robot actor's transitions (the dry run through gateway and perception) are counted", every=5)
    FIGURES["ui_and_real"] = {"page_s": round(time.monotonic() - t0, 1), "robot_senders": robot,
                              "processes": sorted(p["service"] for p in page["processes"])}
    published = stack.cli("port", next(c["name"] for c in stack.containers("dashboard"))).stdout
    assert "127.0.0.1:8080" in published and "0.0.0.0" not in published, published
