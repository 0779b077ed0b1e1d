"""What a user deploys across hosts: the Kubernetes manifests against the Kubernetes schemas
(`kubernetes-validate`, offline) and the worker-only compose file against the Compose Specification."""

from __future__ import annotations

import json

import jsonschema
import kubernetes_validate
import yaml

from conftest import REPO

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
            ("Deployment", "actor"), ("Deployment", "nmpc-demo")} <= set(by)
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
