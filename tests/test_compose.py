"""compose.yaml against the Compose Specification's JSON schema (there is no Docker engine here)."""

from __future__ import annotations

import json

import jsonschema
import pytest
import yaml

from conftest import REPO

SCHEMA = REPO.parent / "shared" / "schemas" / "compose-spec.json"


def compose():
    return yaml.safe_load((REPO / "compose.yaml").read_text())


@pytest.mark.skipif(not SCHEMA.is_file(), reason=f"{SCHEMA} is not present")
def test_compose_file_follows_the_compose_spec():
    jsonschema.validate(compose(), json.loads(SCHEMA.read_text()))


def test_router_image_is_pinned():
    image = compose()["services"]["zenoh"]["image"]
    name, _, tag = image.partition(":")
    assert name == "eclipse/zenoh" and tag and tag != "latest"


def test_every_service_has_a_command_an_image_and_only_env_configuration():
    services = compose()["services"]
    assert {"zenoh", "learner", "actor", "nmpc_demo", "recorder"} <= set(services)
    for name, svc in services.items():
        if name == "zenoh":
            continue
        assert svc["image"].startswith("hgcr") and svc["command"][0] == name.replace("nmpc_demo", "nmpc-demo")
        assert svc["environment"]["ZENOH_CONNECT"] == "tcp/zenoh:7447"
        assert len(svc["command"]) == 1, f"{name}: configure through environment variables, not flags"


@pytest.mark.slow
def test_compose_services_run_as_local_processes_and_do_their_job(tmp_path, router_endpoint):
    """Each service's command with its compose environment, the router address rewritten to a local
    embedded router and the volumes to a temporary folder; small networks (HGCR_DEPTH=4) for speed."""
    import os
    import signal
    import subprocess
    import time

    from common.mcaplog.reader import LogReader
    from conftest import PYTHON

    procs = {}
    services = compose()["services"]
    order = ["recorder", "learner", "nmpc_demo", "actor"]
    for name in order:
        svc = services[name]
        env = {k: v for k, v in os.environ.items() if not k.startswith(("ZENOH_", "HGCR_"))}
        env.update({k: str(v) for k, v in svc["environment"].items()})
        env["ZENOH_CONNECT"] = router_endpoint
        env["HGCR_DEPTH"] = "4"
        env["HGCR_MIN_DEMOS"] = "4"
        env["HGCR_EPISODES"] = env.get("HGCR_EPISODES", "0") if name != "nmpc_demo" else "3"
        for k, v in env.items():
            env[k] = v.replace("/data/", f"{tmp_path}/")
        replicas = svc.get("deploy", {}).get("replicas", 1)
        for i in range(replicas):
            procs[f"{name}-{i}"] = subprocess.Popen(
                [PYTHON, "-m", "services.cli", *svc["command"], "--json"], cwd=REPO, env=env,
                stdout=subprocess.PIPE, stderr=open(tmp_path / f"{name}-{i}.log", "w"), text=True)
        time.sleep(4.0 if name in ("recorder", "learner") else 0.5)
    time.sleep(50)
    results = {}
    for name in ["actor-0", "actor-1", "nmpc_demo-0", "learner-0", "recorder-0"]:
        p = procs[name]
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
        out, _ = p.communicate(timeout=60)
        assert p.returncode == 0, (tmp_path / f"{name}.log").read_text()[-2000:]
        results[name] = json.loads(out.strip().splitlines()[-1])
        time.sleep(0.5)
    learner = results["learner-0"]
    sources = {k.split("/")[3] for k in learner["received_per_sender"]}
    assert sources == {"actor", "demo"} and learner["updates"] > 0 and learner["weights_version"] > 1
    assert sum(1 for k in learner["received_per_sender"] if "/actor/" in k) == 2  # two replicas, two ids
    assert results["actor-0"]["transitions"] > 0 and results["actor-1"]["transitions"] > 0
    logs = list((tmp_path / "logs").glob("*.mcap"))
    assert logs and sum(1 for m in LogReader(logs[0], "hgcr/compose/transitions/**")) >= sum(
        learner["received_per_sender"].values())
