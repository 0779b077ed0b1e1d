"""`hgcr router`, `hgcr ping`, `hgcr real stop`, `hgcr real resume`: the router, and one message or
query each on the bus."""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path
from typing import Any

from common.bus import keys
from common.bus.config import BusSettings, close_session, open_session
from common.bus.lifecycle import stop_on_signals
from common.bus.messages import RobotStop, encode
from common.bus.router import EmbeddedRouter
from common.robot.lease import LeaseError, ask
from services.output import console


def router(listen: list[str], config: Path | None, connect: list[str]) -> dict[str, Any]:
    """The embedded router until SIGTERM or Ctrl-C; RuntimeError naming why it cannot start."""
    stop = stop_on_signals()
    r = EmbeddedRouter(listen, config_file=config, connect=connect).start()
    console.print(f"router listening on {', '.join(r.endpoints)}" + (f" ({config})" if config else ""))
    try:
        stop.wait()
    finally:
        r.close()
    return {"listened": list(r.endpoints)}


def ping(connect: list[str], timeout: float) -> dict[str, Any]:
    """A message from one client session to another through the router (two clients: it reaches the
    other only through the router); ConnectionError naming why when none arrives within ``timeout``."""
    bus = BusSettings.from_env().model_copy(update={"connect_retry_s": timeout, "mode": "client",
                                                    **({"connect": list(connect)} if connect else {})})
    sender, receiver = open_session(bus), open_session(bus)
    back = threading.Event()
    key = f"hgcr/@ping/{os.getpid()}"
    sub = receiver.declare_subscriber(key, lambda sample: back.set())
    deadline = time.monotonic() + max(timeout, 0.5)
    while not back.is_set() and time.monotonic() < deadline:
        sender.put(key, b"ping")
        back.wait(0.1)
    sub.undeclare()
    for session in (sender, receiver):
        close_session(session, grace=0.0)
    if not back.is_set():
        raise ConnectionError(f"the router at {bus.describe()} accepted the sessions but routed nothing between "
                              f"them within {timeout:.0f} s")
    console.print(f"router reachable ({bus.describe()})")
    return {"router": bus.describe(), "reachable": True}


def stop(run: str, robot: str, reason: str) -> dict[str, Any]:
    """The robot's stop: the running move ends, nothing admitted starts, and the stop latches."""
    session = open_session()
    try:
        session.put(keys.robot(run, robot, "stop"), encode(RobotStop(robot=robot, reason=reason)))
    finally:
        close_session(session)
    return {"robot": robot, "stop": reason}


def resume(run: str, robot: str) -> dict[str, Any]:
    """Clear a latched stop on behalf of the lease's holder; ValueError naming why when refused."""
    session = open_session()
    try:
        info = json.loads(ask(session, keys.robot(run, robot, "lease")))
        if not info.get("holder"):
            raise LeaseError("no commander holds the robot's lease: start the robot actor (it takes the lease), "
                             "then resume" + (f" (latched: {info['latched']})" if info.get("latched") else ""))
        result = json.loads(ask(session, keys.robot(run, robot, "resume"), f"holder={info['holder']}"))
    except LeaseError as e:
        raise ValueError(str(e)) from None
    finally:
        close_session(session)
    return {"robot": robot, "holder": info["holder"], "was": result.get("was")}
