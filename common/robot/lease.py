"""One commander at a time: the gateway's lease, and the commander's side of it.

A commander (the robot actor, `hgcr calibrate`, the demo page) declares its liveliness token
``workers/robot/<holder>``, then asks ``robot/<robot>/lease?holder=<holder>&ttl=<s>``. The gateway
grants it when no other holder's lease is running and the holder's token is alive, and from then on
runs commands only if they name that holder; the commander renews it well before ``ttl`` runs out
(`LeaseClient` does, on a thread) and gives it back with ``&release``. A lease that expires, or whose
holder's token goes, ends it: a running move is stopped and the stop latched (docs/real-robot.md).
On a secured router only the robot-actor and operator users may ask for it (`common.bus.security`).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import dataclass

import zenoh

from common.bus import keys

log = logging.getLogger(__name__)

MAX_TTL_S = 60.0
"""The longest lease one request may ask for (s): a commander that hangs loses the robot within this."""


class LeaseError(RuntimeError):
    """The gateway refused the lease, the resume, or did not answer; the text says which and why."""


@dataclass
class LeaseBook:
    """The gateway's record of who holds the robot (times are the gateway's monotonic seconds)."""

    holder: str | None = None
    expires: float = 0.0
    grants: int = 0
    """Leases granted to a new holder (or after an expiry): ids count from zero again for each."""

    def current(self, now: float) -> str | None:
        return self.holder if self.holder is not None and now < self.expires else None

    def acquire(self, holder: str, ttl: float, now: float, alive: bool) -> str:
        """'' and the lease is ``holder``'s for ``ttl`` s (a renewal if it already was), or why not."""
        if not holder:
            return "a lease needs a holder (?holder=<the worker id of your workers/robot/ token>)"
        if not 0 < ttl <= MAX_TTL_S:
            return f"ttl {ttl:g} s is not in (0, {MAX_TTL_S:g}] s"
        if not alive:
            return (f"{holder!r} has no liveliness token workers/robot/{holder}: a commander declares its "
                    "presence before it asks for the robot")
        held = self.current(now)
        if held is not None and held != holder:
            return f"the robot's lease is held by {held!r} for another {self.expires - now:.1f} s"
        if held is None:
            self.grants += 1
        self.holder, self.expires = holder, now + ttl
        return ""

    def release(self, holder: str) -> bool:
        if holder and holder == self.holder:
            self.holder, self.expires = None, 0.0
            return True
        return False

    def check(self, holder: str, now: float) -> str:
        """'' if a command naming ``holder`` may run now, else why not (naming who holds the lease)."""
        held = self.current(now)
        if held is None:
            if self.holder is not None:
                return (f"the lease of {self.holder!r} expired {now - self.expires:.1f} s ago: renew it "
                        "(robot/<robot>/lease) before sending commands")
            return "no commander holds the robot's lease: ask robot/<robot>/lease?holder=<you> first"
        if holder != held:
            return f"the robot's lease is held by {held!r}, not {holder or '(no holder named)'!r}"
        return ""


def ask(session: zenoh.Session, key: str, params: str = "", timeout: float = 10.0) -> bytes:
    """The payload a queryable answers on ``key?params``; `LeaseError` with its error text, or saying
    that nothing answered."""
    for reply in session.get(f"{key}?{params}" if params else key, timeout=timeout):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
        why = reply.err.payload.to_bytes().decode(errors="replace") if reply.err is not None else "an empty reply"
        raise LeaseError(f"{key}: {why}")
    raise LeaseError(f"no answer on {key} within {timeout:.0f} s: is the gateway up (and may this user ask it)?")


class LeaseClient:
    """A commander's lease on one robot: `acquire` once, renewed on a thread every ttl/3 until `close`.

    ``lost`` holds the reason once a renewal was refused or unanswered (the gateway then runs none
    of this holder's commands)."""

    def __init__(self, session: zenoh.Session, run: str, robot: str, holder: str, ttl: float = 10.0) -> None:
        self.session, self.holder, self.ttl = session, holder, float(ttl)
        self.key = keys.robot(run, robot, "lease")
        self.resume_key = keys.robot(run, robot, "resume")
        self.lost = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def acquire(self, timeout: float = 10.0) -> dict:
        """Take the lease; `LeaseError` with the gateway's reason. A token declared just before may not
        have reached the gateway yet: that refusal is asked again until ``timeout``."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                info = json.loads(ask(self.session, self.key, f"holder={self.holder};ttl={self.ttl:g}", timeout))
                break
            except LeaseError as e:
                if "no liveliness token" not in str(e) or time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.lost = ""
        if self._thread is None:
            self._thread = threading.Thread(target=self._renew, name=f"lease {self.holder}", daemon=True)
            self._thread.start()
        return info

    def _renew(self) -> None:
        while not self._stop.wait(self.ttl / 3):
            try:
                ask(self.session, self.key, f"holder={self.holder};ttl={self.ttl:g}", timeout=self.ttl / 3)
                self.lost = ""
            except LeaseError as e:
                if not self.lost:
                    log.error("the robot's lease could not be renewed: %s", e)
                self.lost = str(e)

    def resume(self, timeout: float = 10.0) -> dict:
        """Clear the gateway's stop latch (only the lease holder may)."""
        return json.loads(ask(self.session, self.resume_key, f"holder={self.holder}", timeout))

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5)
        try:
            ask(self.session, self.key, f"holder={self.holder};release", timeout=2.0)
        except LeaseError as e:  # the gateway may be gone first: the lease then just expires
            log.info("lease release: %s", e)
