"""Two hosts for real: the learner's host and a worker host in network namespaces joined by a veth
pair, each with its own router (compose.yaml's learner side, compose.worker.yaml's worker side, as
`hgcr up` plans them), over a shaped link: 1 % random loss each way (iptables), a rate limit (tc
tbf) and 50 ms each way (a user-space relay: this kernel has no netem). The link is then cut for
10 s and restored. Run by `make test-deploy` (root: namespaces, tc, iptables).

The learner's host is this machine's own namespace, so the test watches it directly; the worker
host is the namespace ``hgcr-w``, at 10.77.0.2, the learner's router at 10.77.0.1.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import yaml
from busprocs import stop_processes
from conftest import until

pytestmark = pytest.mark.skipif(os.environ.get("HGCR_TEST_DEPLOY") != "1",
                                reason="network namespaces, tc and iptables: run by `make test-deploy` (HGCR_TEST_DEPLOY=1)")

REPO = Path(__file__).resolve().parents[2]
HERE = Path(__file__).resolve().parent
NS, HOST_IF, NS_IF = "hgcr-w", "hgcr-l0", "hgcr-w0"
A_IP, B_IP = "10.77.0.1", "10.77.0.2"
RATE = "8mbit"
RUN_S = float(os.environ.get("HGCR_DEPLOY_RUN_S", "120"))
OUT = Path(os.environ.get("HGCR_DEPLOY_OUT", "deploy-out"))


def sh(*cmd: str, check: bool = True) -> subprocess.CompletedProcess:
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if check and proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)}: {proc.stderr.strip()}")
    return proc


def in_ns(*cmd: str) -> list[str]:
    return ["ip", "netns", "exec", NS, *cmd]


@pytest.fixture
def link():
    """The worker host's namespace and the shaped veth link to it; removed afterwards."""
    sh("ip", "netns", "del", NS, check=False)
    sh("ip", "link", "del", HOST_IF, check=False)
    sh("ip", "netns", "add", NS)
    sh("ip", "link", "add", HOST_IF, "type", "veth", "peer", "name", NS_IF)
    sh("ip", "link", "set", NS_IF, "netns", NS)
    sh("ip", "addr", "add", f"{A_IP}/24", "dev", HOST_IF)
    sh("ip", "link", "set", HOST_IF, "up")
    sh(*in_ns("ip", "addr", "add", f"{B_IP}/24", "dev", NS_IF))
    sh(*in_ns("ip", "link", "set", NS_IF, "up"))
    sh(*in_ns("ip", "link", "set", "lo", "up"))
    for dev, ns in ((HOST_IF, []), (NS_IF, in_ns())):  # the rate, each way
        sh(*ns, "tc", "qdisc", "add", "dev", dev, "root", "tbf", "rate", RATE, "burst", "32kb", "latency", "400ms")
    for chain in ("INPUT", "OUTPUT"):  # 1 % of the worker host's packets lost, each way
        sh(*in_ns("iptables", "-A", chain, "-i" if chain == "INPUT" else "-o", NS_IF, "-m", "statistic",
                  "--mode", "random", "--probability", "0.01", "-j", "DROP"))
    yield
    sh("ip", "link", "del", HOST_IF, check=False)
    sh("ip", "netns", "del", NS, check=False)


def cut(on: bool) -> None:
    """Drop everything on the worker host's side of the link (on), or stop dropping (off)."""
    for chain, flag in (("INPUT", "-i"), ("OUTPUT", "-o")):
        sh(*in_ns("iptables", "-I" if on else "-D", chain, *(["1"] if on else []), flag, NS_IF, "-j", "DROP"))


def test_a_worker_host_across_a_shaped_and_cut_link_loses_nothing(link, tmp_path):
    from common.bus.config import BusSettings, close_session, open_session
    from common.bus.lifecycle import MetricsWatcher
    from common.bus.router import EmbeddedRouter
    from services.supervisor.topology import plan

    run = "twohosts"
    a, b = f"tcp/{A_IP}:7447", "tcp/127.0.0.1:7447"
    relay_port = 17447  # in the worker host: its router links to the learner's through the delay relay
    learner_host = plan(yaml.safe_load((REPO / "compose.yaml").read_text()), endpoint=a, out=tmp_path / "a", run=run,
                        scale={"actor": 0, "nmpc_demo": 0, "evaluator": 0}, env={"learner": {"HGCR_MIN_DEMOS": "3"}})
    worker_host = plan(yaml.safe_load((REPO / "compose.worker.yaml").read_text()), endpoint=b, out=tmp_path / "b",
                       run=run, env={"*": {"HGCR_TASK": "diagonal-fold", "HGCR_MODE": "simple"},
                                     "nmpc_demo": {"HGCR_EPISODES": "3"}})
    running: dict[str, subprocess.Popen] = {}
    logs = tmp_path / "logs"
    logs.mkdir()
    for d in ("a", "b"):
        (tmp_path / d / "logs").mkdir(parents=True)

    def start(name: str, args: list[str], env: dict[str, str], worker_side: bool) -> None:
        running[name] = subprocess.Popen(in_ns(*args) if worker_side else args, cwd=REPO, env=env,
                                         stdout=subprocess.PIPE, stderr=open(logs / f"{name}.log", "w"), text=True)

    env = {**os.environ, "PYTHONPATH": str(REPO)}
    py = sys.executable
    router_a = EmbeddedRouter(a).start()
    start("relay", [py, str(HERE / "relay.py"), "127.0.0.1", str(relay_port), A_IP, "7447", "0.05"], env, True)
    start("router-b", [py, "-m", "services.cli", "router", "--listen", b, "--connect",
                       f"tcp/127.0.0.1:{relay_port}"], env, True)
    session = open_session(BusSettings(connect=[a]))
    metrics = MetricsWatcher(session, run)
    results: dict[str, tuple[int | None, str]] = {}
    figures: dict[str, Any] = {"rate": RATE, "loss": "1 % each way", "delay_ms_each_way": 50}
    try:
        for p in learner_host:
            start(p.name, p.args, p.env, False)
        for p in worker_host:
            start(p.name, p.args, p.env, True)
        actors = ("actor/actor-0", "actor/actor-1")
        t0 = time.monotonic()
        until(lambda: all(metrics.get(w, "policy_version") > 0 for w in actors), 600,
              "weights to reach both actors on the worker host across the link")
        figures["first_weights_s"] = round(time.monotonic() - t0, 1)
        probe = subprocess.run(in_ns(py, str(HERE / "weights_probe.py"), b, run, "30"), cwd=REPO, env=env,
                               capture_output=True, text=True, timeout=120)
        figures["weights"] = json.loads(probe.stdout.strip().splitlines()[-1])
        sent0, t_rate = sum(metrics.get(w, "transitions") for w in actors), time.monotonic()
        time.sleep(RUN_S / 2)  # the run's length before the cut
        figures["transitions_per_s"] = round((sum(metrics.get(w, "transitions") for w in actors) - sent0)
                                             / (time.monotonic() - t_rate), 2)
        at_cut = {w: metrics.get(w, "transitions") for w in actors}
        cut(True)
        time.sleep(10.0)  # the cut's length
        cut(False)
        t_back = time.monotonic()
        until(lambda: all(metrics.get(w, "acked") >= at_cut[w] for w in actors), 180,
              "the actors' transitions from before the cut acknowledged after it")
        figures["ack_after_cut_s"] = round(time.monotonic() - t_back, 1)
        time.sleep(RUN_S / 2)  # the run's length after the cut
    finally:
        results.update(stop_processes(running, [p.name for p in worker_host[::-1] + learner_host[::-1]]
                                      + ["router-b", "relay"]))
        metrics.close()
        close_session(session)
        router_a.close()
        OUT.mkdir(parents=True, exist_ok=True)
        (OUT / "two-hosts.json").write_text(json.dumps(figures, indent=1) + "\n")
    for p in worker_host + learner_host:
        code = results[p.name][0]
        assert code == 0, (p.name, (logs / f"{p.name}.log").read_text()[-2000:])
    got = {p.name: json.loads(results[p.name][1].strip().splitlines()[-1]) for p in worker_host + learner_host}
    learner, recorder = got["learner-0"], got["recorder-0"]
    sent = {r["key"]: r["transitions"] for r in got.values() if "key" in r}
    recorded = {k: v for k, v in recorder["per_key"].items() if "/transitions/" in k}
    figures.update(sent=sent, received=learner["received_per_sender"], recorded=recorded,
                   weights_version=learner["weights_version"])
    (OUT / "two-hosts.json").write_text(json.dumps(figures, indent=1) + "\n")
    assert len(sent) == 3 and all(n > 0 for n in sent.values()), sent
    assert learner["received_per_sender"] == sent == recorded, (learner["gaps_per_sender"], sent, recorded)
    assert learner["missing"] == 0 and not learner["gaps_per_sender"]
    for w in actors:  # the actors went on sending after the cut
        assert sent[f"hgcr/{run}/transitions/{w}"] > at_cut[w]
