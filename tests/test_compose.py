"""compose.yaml against the Compose Specification's JSON schema (there is no Docker engine here)."""

from __future__ import annotations

import json

import jsonschema
import pytest
import yaml

from conftest import REPO

SCHEMA = REPO / "tests" / "data" / "compose-spec.json"
"""The Compose Specification's schema (tests/data/README.md says where it comes from)."""


def compose():
    return yaml.safe_load((REPO / "compose.yaml").read_text())


def test_compose_file_follows_the_compose_spec():
    jsonschema.validate(compose(), json.loads(SCHEMA.read_text()))


def test_router_image_is_pinned():
    image = compose()["services"]["zenoh"]["image"]
    name, _, tag = image.partition(":")
    assert name == "eclipse/zenoh" and tag and tag != "latest"


def test_every_service_has_a_command_an_image_and_only_env_configuration():
    services = compose()["services"]
    assert {"zenoh", "learner", "actor", "nmpc_demo", "recorder"} <= set(services)
    built = [name for name, svc in services.items() if "build" in svc]
    assert built == ["recorder"], "the image is built once; the other services reuse it"
    for name, svc in services.items():
        if name == "zenoh":
            continue
        assert svc["image"] == "hgcr:latest" and svc["command"][0] in (
            "recorder", "learner", "actor", "nmpc-demo", "gateway", "perception", "dashboard")
        assert len(svc["command"]) == 1, f"{name}: configure through environment variables, not flags"
        assert svc["environment"]["ZENOH_CONNECT"] == "tcp/zenoh:7447"
        assert svc["environment"]["OMP_NUM_THREADS"] == "1" and "RUST_LOG" in svc["environment"]
        assert svc["restart"] == "on-failure"
        assert svc["depends_on"]["zenoh"]["condition"] == "service_healthy"


def test_the_router_has_a_healthcheck_and_listens_on_loopback_unless_asked():
    router = compose()["services"]["zenoh"]
    assert router["healthcheck"]["test"][0] == "CMD" and "8000" in " ".join(router["healthcheck"]["test"])
    assert "--rest-http-port" in router["command"]
    assert router["ports"] == ["${HGCR_ROUTER_BIND:-127.0.0.1}:7447:7447"]


def test_up_plans_exactly_the_compose_topology(tmp_path):
    """`hgcr up` runs what compose.yaml says: its services (the router excepted), replicas, environment
    and start order; --scale and profiles work as with docker compose."""
    from services.supervisor.topology import plan, start_order

    c = compose()
    procs = plan(c, endpoint="tcp/127.0.0.1:1", out=tmp_path, run="r")
    names = [p.name for p in procs]
    assert names == ["recorder-0", "learner-0", "actor-0", "actor-1", "nmpc_demo-0"]
    for p in procs:
        svc = c["services"][p.service]
        for k, v in svc["environment"].items():
            if k not in ("ZENOH_CONNECT", "HGCR_RUN"):
                assert p.env[k] == str(v).replace("/data/", f"{tmp_path}/"), (p.name, k)
        assert p.env["ZENOH_CONNECT"] == "tcp/127.0.0.1:1" and p.env["HGCR_RUN"] == "r"
        assert p.env["HGCR_WORKER"] == p.name and p.args[3] == svc["command"][0]
    assert start_order(c["services"]).index("recorder") < start_order(c["services"]).index("learner")
    more = plan(c, endpoint="e", out=tmp_path, run="r", scale={"actor": 3, "nmpc_demo": 0}, profiles=("oracle",))
    assert [p.name for p in more] == ["recorder-0", "learner-0", "actor-0", "actor-1", "actor-2", "oracle_demo-0"]
    with pytest.raises(ValueError, match="oracle_demo"):
        plan(c, endpoint="e", out=tmp_path, run="r", scale={"oracle_demo": 1})


@pytest.mark.slow
def test_services_started_in_the_wrong_order_still_run_losslessly(tmp_path):
    """The compose topology started backwards (workers first, then learner, then recorder) and the
    router last, 8 s later: clients retry until the router is up, workers send only once a learner is
    alive and the learner declares itself only once the recorder is. Everything sent is received and
    recorded, every process exits 0. Small networks (HGCR_DEPTH=4) for speed."""
    import signal
    import subprocess
    import time

    from common.bus.router import EmbeddedRouter, free_tcp_endpoint
    from services.supervisor.topology import plan
    from conftest import REPO

    endpoint = free_tcp_endpoint()
    procs = plan(compose(), endpoint=endpoint, out=tmp_path, run="order", env={
        "learner": {"HGCR_DEPTH": "4", "HGCR_MIN_DEMOS": "3"}, "nmpc_demo": {"HGCR_EPISODES": "3"}})  # a diagonal fold: one transition
    running = {}
    for p in reversed(procs):
        running[p.name] = subprocess.Popen(p.args, cwd=REPO, env=p.env, stdout=subprocess.PIPE,
                                           stderr=open(tmp_path / f"{p.name}.log", "w"), text=True)
        time.sleep(0.5)
    time.sleep(8.0)
    results = {}
    with EmbeddedRouter(endpoint):
        time.sleep(35)
        for p in procs[::-1]:  # workers first, recorder last
            proc = running[p.name]
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
            out, _ = proc.communicate(timeout=90)
            log = (tmp_path / f"{p.name}.log").read_text()
            assert proc.returncode == 0, log[-2000:]
            results[p.name] = json.loads(out.strip().splitlines()[-1])
            time.sleep(0.5)
    assert "not reachable yet" in (tmp_path / "nmpc_demo-0.log").read_text()
    learner, recorder = results["learner-0"], results["recorder-0"]
    sent = {f"hgcr/order/transitions/{r['source']}/{name}": r["transitions"]
            for name, r in results.items() if "source" in r}
    assert len(sent) == 3 and all(n > 0 for n in sent.values()), sent
    recorded = {k: v for k, v in recorder["per_key"].items() if "/transitions/" in k}
    assert sent == learner["received_per_sender"] == recorded
    assert learner["missing"] == 0 and learner["updates"] > 0 and learner["weights_version"] > 1


def test_up_ui_runs_the_dashboard_on_loopback(tmp_path):
    """`hgcr up --ui` adds compose.yaml's `dashboard` (profile ui), served on this machine's loopback and not
    on every interface as inside its container; without --ui it is not planned."""
    from services.supervisor.up import UpConfig, plan as up_plan

    assert "dashboard" not in {p.service for p in up_plan(UpConfig(out=tmp_path))}
    (dash,) = [p for p in up_plan(UpConfig(out=tmp_path, ui=True, ui_port=9123)) if p.service == "dashboard"]
    assert compose()["services"]["dashboard"]["environment"]["HGCR_HOST"] == "0.0.0.0"
    assert dash.env["HGCR_HOST"] == "127.0.0.1" and dash.env["HGCR_PORT"] == "9123"
    assert dash.args[-2:] == ["dashboard", "--json"]
