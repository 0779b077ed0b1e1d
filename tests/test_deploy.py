"""What a user deploys across hosts: the Kubernetes manifests against the Kubernetes schemas
(`kubernetes-validate`, offline) and the worker-only compose file against the Compose Specification."""

from __future__ import annotations

import json
import os
import time

import jsonschema
import kubernetes_validate
import pytest
import yaml
from busprocs import stop_processes
from conftest import REPO, until

K8S = sorted((REPO / "deploy" / "k8s").glob("*.yaml"))


def _resources() -> list[dict]:
    return [doc for path in K8S for doc in yaml.safe_load_all(path.read_text()) if doc]


def test_kubernetes_manifests_validate_against_the_schemas():
    assert K8S, "deploy/k8s holds the manifests"
    version = kubernetes_validate.latest_version()
    for doc in _resources():
        kubernetes_validate.validate(doc, version, strict=True)  # raises, naming the field, if not


def test_the_manifests_deploy_the_compose_topology():
    """Router Deployment and Service, learner StatefulSet (with the recorder) keeping checkpoints and
    logs on volumes, actor and demo-worker Deployments with replicas; the same image tags and
    environment rules as compose.yaml."""
    by = {(d["kind"], d["metadata"]["name"]): d for d in _resources()}
    assert {("Deployment", "zenoh"), ("Service", "zenoh"), ("StatefulSet", "learner"),
            ("Deployment", "actor"), ("Deployment", "nmpc-demo"), ("Deployment", "evaluator")} <= set(by)
    compose = yaml.safe_load((REPO / "compose.yaml").read_text())
    assert by["Deployment", "zenoh"]["spec"]["template"]["spec"]["containers"][0]["image"] == \
        compose["services"]["zenoh"]["image"]
    learner = by["StatefulSet", "learner"]["spec"]
    assert {v["metadata"]["name"] for v in learner["volumeClaimTemplates"]} == {"checkpoints", "logs"}
    assert {c["args"][0] for c in learner["template"]["spec"]["containers"]} == {"learner", "recorder"}
    assert by["Deployment", "actor"]["spec"]["replicas"] >= 1
    for doc in _resources():
        if doc["kind"] in ("Deployment", "StatefulSet") and doc["metadata"]["name"] != "zenoh":
            for c in doc["spec"]["template"]["spec"]["containers"]:
                env = {e["name"]: e["value"] for e in c["env"]}
                assert env["ZENOH_CONNECT"] == "tcp/zenoh:7447" and env["OMP_NUM_THREADS"] == "1", c["name"]
                assert len(c["args"]) == 1, f"{c['name']}: configure through environment variables"


def test_the_worker_host_compose_file_links_its_router_to_the_learners():
    worker = yaml.safe_load((REPO / "compose.worker.yaml").read_text())
    jsonschema.validate(worker, json.loads((REPO / "tests" / "data" / "compose-spec.json").read_text()))
    router = worker["services"]["zenoh"]["command"]
    assert router[router.index("--connect") + 1].startswith("${HGCR_LEARNER_ROUTER:?")
    assert {"actor", "nmpc_demo"} <= set(worker["services"]) and "learner" not in worker["services"]
    for name in ("actor", "nmpc_demo"):
        assert worker["services"][name]["environment"]["ZENOH_CONNECT"] == "tcp/zenoh:7447"


def test_hgcr_up_plans_a_worker_host_from_its_compose_file_as_compose_does(tmp_path):
    """`HGCR_LEARNER_ROUTER=… hgcr up --compose compose.worker.yaml` means what the same line means to
    docker compose: the ``${VAR:-default}`` in the file are filled from the caller's environment, the
    embedded router links to the learner's router, and without the variable the plan stops, naming it."""
    from services.supervisor import topology
    from services.supervisor.up import UpSettings, plan, router_links

    path = REPO / "compose.worker.yaml"
    c = UpSettings(compose=path, out=tmp_path, run="w", listen="tcp/127.0.0.1:7448")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("HGCR_LEARNER_ROUTER", "tcp/10.0.0.5:7447")
        mp.setenv("HGCR_TASK", "axis-fold")
        mp.delenv("HGCR_MODE", raising=False)
        procs = plan(c)
        assert router_links(c) == ["tcp/10.0.0.5:7447"]
        assert router_links(UpSettings(compose=path, connect=["tcp/10.0.0.6:7447"])) == ["tcp/10.0.0.6:7447"]
        mp.delenv("HGCR_LEARNER_ROUTER")
        with pytest.raises(ValueError, match="HGCR_LEARNER_ROUTER is not set: set HGCR_LEARNER_ROUTER to"):
            router_links(c)
    assert [p.name for p in procs] == ["actor-0", "actor-1", "nmpc_demo-0"]
    for p in procs:
        assert p.env["HGCR_TASK"] == "axis-fold" and p.env["HGCR_MODE"] == "simple", p.env
        assert p.env["ZENOH_CONNECT"] == "tcp/127.0.0.1:7448" and p.env["HGCR_RUN"] == "w"
        # every ${…} of the file was filled (the caller's own variables pass through as they are:
        # make, for one, exports MAKEOVERRIDES=${-*-command-variables-*-})
        assert not any("${" in v for k, v in p.env.items() if os.environ.get(k) != v), p.env
    assert topology.router_links(topology.load()) == []  # compose.yaml's router links nowhere
    env = {"A": "1", "E": ""}
    assert topology.interpolate("$A ${A} ${B:-x y} ${E:-d} ${E-d} $$A ${B-}", env) == "1 1 x y d  $A "
    with pytest.raises(ValueError, match="E is not set: must be set"):
        topology.interpolate("${E:?must be set}", env)
    assert topology.interpolate("${E?never}", env) == ""


@pytest.mark.slow
def test_a_worker_host_trains_through_linked_routers_and_a_cut_link_loses_nothing(tmp_path):
    """Two hosts as a user deploys them, on loopback: compose.yaml's learner host (recorder and learner
    on router A) and compose.worker.yaml's worker host (two actors and an NMPC demo worker on router B,
    B linked to A), started the wrong way round: workers first, then the learner, then the recorder,
    and both routers once each has tried its own (clients retry until their router is up, workers send only once a
    learner is alive, the learner declares itself only once the recorder is). Weights cross the link
    one way and transitions the other. Router B then stops for 3 s and comes back on its port: the
    workers reconnect by themselves, and what they produced while no subscriber matched their keys
    was held and arrives after the link is back, in order (an earlier version lost the 4 transitions
    each actor sent during the cut); what was inside the dying router, and what went out in the first
    moments after the match came back (lost in one run in fifteen before senders confirmed it), is sent
    again until acked and skipped where it had arrived, so the run stays lossless: every transition
    sent is in the learner once and in the log once, key by key, and every process exits 0."""
    import subprocess

    from common.bus.config import BusSettings, close_session, open_session
    from common.bus.lifecycle import MetricsWatcher
    from common.bus.router import EmbeddedRouter, free_tcp_endpoint
    from services.supervisor.topology import plan

    run = "hosts"
    a, b = free_tcp_endpoint(), free_tcp_endpoint()
    learner_host = plan(yaml.safe_load((REPO / "compose.yaml").read_text()), endpoint=a, out=tmp_path, run=run,
                        scale={"actor": 0, "nmpc_demo": 0, "evaluator": 0},
                        env={"learner": {"HGCR_DEPTH": "4", "HGCR_MIN_DEMOS": "3"}})
    worker_host = plan(yaml.safe_load((REPO / "compose.worker.yaml").read_text()), endpoint=b, out=tmp_path,
                       run=run, env={"*": {"HGCR_TASK": "diagonal-fold", "HGCR_MODE": "simple"},
                                     "nmpc_demo": {"HGCR_EPISODES": "3"}})
    assert [p.name for p in learner_host] == ["recorder-0", "learner-0"]
    assert [p.name for p in worker_host] == ["actor-0", "actor-1", "nmpc_demo-0"]
    running: dict[str, subprocess.Popen] = {}

    def start(procs) -> None:
        for p in procs:
            running[p.name] = subprocess.Popen(p.args, cwd=REPO, env=p.env, stdout=subprocess.PIPE,
                                               stderr=open(tmp_path / f"{p.name}.log", "w"), text=True)

    results: dict[str, tuple[int, str]] = {}
    router_a = router_b = session = metrics = None
    try:
        start(worker_host)
        start(learner_host[::-1])  # the learner before its recorder
        until(lambda: all("not reachable yet" in (tmp_path / f"{name}.log").read_text() for name in running), 120,
              "every process to have tried its router before there is one")
        router_a = EmbeddedRouter(a).start()
        router_b = EmbeddedRouter(b, connect=[a]).start()
        session = open_session(BusSettings(connect=[a]))
        metrics = MetricsWatcher(session, run)
        actors = ("actor/actor-0", "actor/actor-1")
        until(lambda: all(metrics.get(w, "transitions") >= 2 and metrics.get(w, "policy_version") > 0
                          for w in actors) and metrics.get("learner/learner-0", "updates") > 0, 150,
              "both actors to send with the learner's weights")
        at_cut = {w: metrics.get(w, "transitions") for w in actors}
        acked_before = {w: metrics.get(w, "acked") for w in actors}
        router_b.close()  # the link (and the worker host's router) goes away …
        time.sleep(3.0)
        router_b = EmbeddedRouter(b, connect=[a]).start()  # … and comes back on the same port
        until(lambda: all(metrics.get(w, "acked") >= at_cut[w] for w in actors), 90,
              "the actors to reconnect and have transitions sent after the cut acknowledged")
    finally:
        # workers first, the recorder last
        results.update(stop_processes(running, [p.name for p in worker_host[::-1] + learner_host[::-1]]))
        if metrics is not None:
            metrics.close()
        if session is not None:
            close_session(session)
        for router in (router_b, router_a):
            if router is not None:
                router.close()
    for name, (code, _) in results.items():
        assert code == 0, (name, (tmp_path / f"{name}.log").read_text()[-2000:])
    got = {name: json.loads(out.strip().splitlines()[-1]) for name, (_, out) in results.items()}
    learner, recorder = got["learner-0"], got["recorder-0"]
    sent = {f"hgcr/{run}/transitions/{r['source']}/{name}": r["transitions"] for name, r in got.items() if "source" in r}
    assert len(sent) == 3 and all(n > 0 for n in sent.values()), sent
    recorded = {k: v for k, v in recorder["per_key"].items() if "/transitions/" in k}
    assert recorded == learner["received_per_sender"]  # the log holds what the learner holds
    assert learner["received_per_sender"] == sent, (learner["gaps_per_sender"], sent)  # nothing lost
    assert learner["missing"] == 0 and not learner["gaps_per_sender"]
    assert recorder["duplicates"] <= sum(got[w.split("/")[1]]["resent"] for w in actors) + got["nmpc_demo-0"]["resent"]
    for w in actors:  # sent before and after the cut, and acknowledged before it
        assert 0 <= acked_before[w] < at_cut[w] <= sent[f"hgcr/{run}/transitions/{w}"] - 1, (w, acked_before, at_cut)
    assert learner["updates"] > 0 and learner["weights_version"] > 1, learner
