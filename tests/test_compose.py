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
            "recorder", "learner", "actor", "nmpc-demo", "evaluator", "gateway", "perception", "dashboard")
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
    assert names == ["recorder-0", "learner-0", "actor-0", "actor-1", "evaluator-0", "nmpc_demo-0"]
    for p in procs:
        svc = c["services"][p.service]
        for k, v in svc["environment"].items():
            if k not in ("ZENOH_CONNECT", "HGCR_RUN"):
                assert p.env[k] == str(v).replace("/data/", f"{tmp_path}/"), (p.name, k)
        assert p.env["ZENOH_CONNECT"] == "tcp/127.0.0.1:1" and p.env["HGCR_RUN"] == "r"
        assert p.env["HGCR_WORKER"] == p.name and p.args[3] == svc["command"][0]
    assert start_order(c["services"]).index("recorder") < start_order(c["services"]).index("learner")
    more = plan(c, endpoint="e", out=tmp_path, run="r", scale={"actor": 3, "nmpc_demo": 0}, profiles=("oracle",))
    assert [p.name for p in more] == ["recorder-0", "learner-0", "actor-0", "actor-1", "actor-2", "evaluator-0",
                                      "oracle_demo-0"]
    with pytest.raises(ValueError, match="oracle_demo"):
        plan(c, endpoint="e", out=tmp_path, run="r", scale={"oracle_demo": 1})


def test_up_ui_runs_the_dashboard_on_loopback(tmp_path):
    """`hgcr up --ui` adds compose.yaml's `dashboard` (profile ui), served on this machine's loopback and not
    on every interface as inside its container; without --ui it is not planned."""
    from services.supervisor.up import UpSettings
    from services.supervisor.up import plan as up_plan

    assert "dashboard" not in {p.service for p in up_plan(UpSettings(out=tmp_path))}
    (dash,) = [p for p in up_plan(UpSettings(out=tmp_path, ui=True, ui_port=9123)) if p.service == "dashboard"]
    assert compose()["services"]["dashboard"]["environment"]["HGCR_HOST"] == "0.0.0.0"
    assert dash.env["HGCR_HOST"] == "127.0.0.1" and dash.env["HGCR_PORT"] == "9123"
    assert dash.args[-2:] == ["dashboard", "--json"]


def test_up_validate_runs_the_validator_on_the_validation_starts_keeping_into_the_runs_checkpoints(tmp_path):
    """`hgcr up --validate` adds compose.yaml's `validator` (profile validate): the evaluator's command on
    the validation starts, keeping into the run's checkpoints folder, where `hgcr up` looks for it
    after the run; without --validate it is not planned."""
    from services.supervisor.up import UpSettings
    from services.supervisor.up import plan as up_plan

    assert "validator" not in {p.service for p in up_plan(UpSettings(out=tmp_path))}
    (val,) = [p for p in up_plan(UpSettings(out=tmp_path, validate=True, task="axis-fold")) if p.service == "validator"]
    assert val.args[-2:] == ["evaluator", "--json"] and val.name == val.env["HGCR_WORKER"] == "validator-0"
    assert val.env["HGCR_SPLIT"] == "validation" and val.env["HGCR_TASK"] == "axis-fold"
    assert val.env["HGCR_KEEP"] == f"{tmp_path}/checkpoints/validated.pt"


def test_up_engine_reaches_every_simulating_service(tmp_path, monkeypatch):
    """`hgcr up --engine mujoco` sets HGCR_ENGINE for the actors and the NMPC workers, and each builds its
    env on MuJoCo's cloth from that variable alone; the NMPC worker without its stopping rule acts the
    task's t_m, and its δ rule and overshoot reach the demonstrator."""
    pytest.importorskip("mujoco")
    from common.sim.flex import FlexClothWorld
    from services.actor.loop import sim_env
    from services.actor.settings import ActorSettings
    from services.nmpc_demo.loop import demo_env
    from services.nmpc_demo.settings import NMPCDemoSettings
    from services.supervisor.up import UpSettings
    from services.supervisor.up import plan as up_plan

    procs = {p.service: p for p in up_plan(UpSettings(out=tmp_path, task="flatten", engine="mujoco"))}
    assert procs["actor"].env["HGCR_ENGINE"] == procs["nmpc_demo"].env["HGCR_ENGINE"] == "mujoco"
    assert {p.env["HGCR_ENGINE"] for p in up_plan(UpSettings(out=tmp_path))} == {"pybullet"}  # compose.yaml's
    for name in ("actor", "nmpc_demo"):
        for k, v in procs[name].env.items():
            if k.startswith("HGCR_"):
                monkeypatch.setenv(k, v)
        monkeypatch.setenv("HGCR_STOP", "false")
        monkeypatch.setenv("HGCR_DELTA_RULE", "zero")
        monkeypatch.setenv("HGCR_OVERSHOOT", "0.16")
        env = sim_env(ActorSettings()) if name == "actor" else demo_env(NMPCDemoSettings())
        try:
            assert isinstance(env.world, FlexClothWorld) and env.task == "flatten" and env.t_max == 10, name
        finally:
            env.close()
    cfg = NMPCDemoSettings().demo_config()
    assert (cfg.stop, cfg.delta_rule, cfg.overshoot) == (False, "zero", 0.16)
    with pytest.raises(ValueError, match="engine"):
        monkeypatch.setenv("HGCR_ENGINE", "bullet")
        NMPCDemoSettings()
