"""The robot as an env: each action goes to the gateway, the next state comes from perception.

It has the ClothEnv interface the actor's rollout uses (``reset(seed)``, ``step(action)`` with
``e_t``, ``f_t``, ``advanced`` in the info), and computes rewards from the perceived states with the
task's definition. ``reset``: a simulated cell is put back to the seed's start state through
``robot/<robot>/reset``; a real one waits ``reset_wait`` seconds for the operator. Then perception is
asked to detect and number the endpoints afresh.
"""

from __future__ import annotations

import json
import logging
import queue
import time
from typing import Any

import numpy as np
import zenoh

from common.bus import keys
from common.bus.messages import MessageError, PerceptionState, RobotCommand, RobotResult, decode
from common.bus.pubsub import LatestSender
from common.robot.lease import LeaseClient, LeaseError, ask
from common.tasks import DELTA_MAX, task_spec, workspace_box

log = logging.getLogger(__name__)


class RobotEnvError(RuntimeError):
    """The gateway or perception did not answer; the text names which and what was awaited."""


class StateRefused(RobotEnvError):
    """Perception could not give a state it trusts (it failed a plausibility gate): nothing acts on it,
    and the text holds perception's reasons."""


class RobotRefused(RobotEnvError):
    """The gateway refused the action before anything moved (a latched stop, the lease, a limit): no
    transition happened, and the text is the gateway's reason."""


class RobotEnv:
    def __init__(self, session: zenoh.Session, run: str, task: str, mode: str, robot: str, camera: str,
                 reset: str = "sim", reset_wait: float = 30.0, result_timeout: float = 120.0,
                 state_timeout: float = 20.0, holder: str = "robot-actor") -> None:
        """``holder``: the worker id of this process's ``workers/robot/<holder>`` token, under which it
        takes the robot's lease (`common.robot.lease`) at the first reset and renews it until `close`."""
        self.session, self.run, self.robot, self.camera = session, run, robot, camera
        self.task, self.mode, self.spec = task, mode, task_spec(task)
        self.t_max = self.spec.max_actions(mode)
        self.reset_mode, self.reset_wait = reset, reset_wait
        self.result_timeout, self.state_timeout = result_timeout, state_timeout
        self.workspace = workspace_box()
        self._commands = LatestSender(session, keys.robot(run, robot, "command"))
        self._command_id = time.time_ns() // 1_000_000  # above any id an earlier actor used
        self._results: queue.Queue[RobotResult] = queue.Queue()
        self._states: queue.Queue[PerceptionState] = queue.Queue()
        self._subs = [
            session.declare_subscriber(keys.robot(run, robot, "result"), self._on(RobotResult, self._results)),
            session.declare_subscriber(keys.perception_state(run, camera), self._on(PerceptionState, self._states))]
        self._state: np.ndarray | None = None
        self._t = 0
        self.lease = LeaseClient(session, run, robot, holder)
        self._leased = False

    def _ensure_lease(self) -> None:
        """Take the robot's lease (again, after it was lost): the gateway runs only its holder's commands."""
        if self._leased and not self.lease.lost:
            return
        try:
            self.lease.acquire()
        except LeaseError as e:
            raise RobotEnvError(f"the robot's lease: {e}") from None
        self._leased = True

    @staticmethod
    def _on(kind, q: queue.Queue):
        def handler(sample: zenoh.Sample) -> None:
            try:
                q.put(decode(sample.payload.to_bytes(), kind))
            except MessageError as e:
                log.warning("bad %s: %s", kind.__name__, e)
        return handler

    def endpoints(self, state: np.ndarray | None = None) -> np.ndarray:
        state = self._state if state is None else state
        if state is None:
            raise RuntimeError("call reset() before endpoints()")
        return self.spec.endpoints_of(state)

    def _query(self, key: str, params: str = "", timeout: float = 30.0) -> bytes:
        try:
            return ask(self.session, key, params, timeout)
        except LeaseError as e:  # (the same question-and-answer as the lease's)
            raise RobotEnvError(str(e)) from None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        self._ensure_lease()
        if self.reset_mode == "sim":
            self._query(keys.robot(self.run, self.robot, "reset"), f"seed={int(seed or 0)}")
        else:
            log.info("reset the cloth for the next episode: %.0f s", self.reset_wait)
            time.sleep(self.reset_wait)
        msg = decode(self._query(keys.perception_detect(self.run, self.camera), timeout=self.state_timeout),
                     PerceptionState)
        if msg.reasons:
            raise StateRefused(f"perception does not trust the start state: {'; '.join(msg.reasons)}")
        self._state, self._t = msg.state.astype(np.float32), 0
        while not self._states.empty():  # states older than this one
            self._states.get_nowait()
        return self._state.copy(), {"e_t": self.spec.error(self._state), "f_t": msg.f_t, "state_source": "camera"}

    def _clip(self, action: dict[str, Any]) -> tuple[int, np.ndarray, np.ndarray]:
        lo, hi = self.workspace
        p_g = int(action["p_g"])
        if not 0 <= p_g < self.spec.endpoints:
            raise ValueError(f"action `p_g` = {p_g} is not an endpoint index")
        delta = np.clip(np.asarray(action["delta"], np.float64), -DELTA_MAX, DELTA_MAX)
        p_p = np.clip(np.asarray(action["p_p"], np.float64), lo, hi)
        if not (np.isfinite(delta).all() and np.isfinite(p_p).all()):
            raise ValueError("action holds NaN or inf")
        return p_g, delta, p_p

    def step(self, action: dict[str, Any]):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        p_g, delta, p_p = self._clip(action)
        lo, hi = self.workspace
        endpoint = self.endpoints()[p_g]
        g_t = np.clip(endpoint + delta, lo, hi)
        # the simulator grasps the cloth node nearest g_t horizontally, whatever g_t's height (docs/sim.md),
        # so a policy trained there says nothing with δ_z: grasp at the cloth's perceived height instead of
        # closing on air above it (or pressing into the table below it)
        g_t[2] = np.clip(endpoint[2], lo[2], hi[2])
        e_prev, f_prev = self.spec.error(self._state), self.spec.f_of(self._state)
        self._ensure_lease()
        self._command_id += 1
        cid = self._command_id
        self._commands.put(RobotCommand(robot=self.robot, command_id=cid, task=self.task, p_g=p_g,
                                        delta=delta.astype(np.float32), g_t=g_t.astype(np.float32),
                                        p_p=p_p.astype(np.float32), policy_version=-1, holder=self.lease.holder))
        result = self._await_result(cid)
        if result.refused:  # nothing moved: there is no transition to report
            raise RobotRefused(f"the gateway refused command {cid}: {result.error}")
        self._t += 1
        info: dict[str, Any] = {"g_t": g_t, "command_id": cid}
        if not result.ok:
            info.update(error=f"robot: {result.error}", e_t=e_prev, f_t=f_prev, advanced=False)
            self._truth(info)
            return self._state.copy(), 0.0, False, True, info  # truncated: the episode cannot go on
        state = self._await_state(cid)
        self._state = state.state.astype(np.float32)
        e_t, f_t = self.spec.error(self._state), float(state.f_t)
        done = self.spec.episode_done(self._t, self.t_max, e_t, f_t)
        r = self.spec.reward(done, e_prev, e_t, f_prev, f_t)
        info.update(e_t=e_t, f_t=f_t, advanced=self.spec.advanced(e_prev, e_t, f_prev, f_t))
        if done:
            self._truth(info)
        return self._state.copy(), float(r), done, False, info

    def _truth(self, info: dict[str, Any]) -> None:
        """At an episode's end, a simulated cell's ground truth: where the cloth really is, its final reward."""
        if self.reset_mode == "sim":
            truth = json.loads(self._query(keys.robot(self.run, self.robot, "reset"), "truth"))
            info["state_mesh"] = np.asarray(truth["state"], np.float32)
            info["true_final_reward"] = float(truth["final_reward"])

    def _await_result(self, cid: int) -> RobotResult:
        deadline = time.monotonic() + self.result_timeout
        while time.monotonic() < deadline:
            try:
                r = self._results.get(timeout=0.5)
            except queue.Empty:
                continue
            if r.command_id == cid:
                return r
        raise RobotEnvError(f"no result for command {cid} on {keys.robot(self.run, self.robot, 'result')} "
                            f"within {self.result_timeout:.0f} s: is the gateway up?")

    def _await_state(self, cid: int) -> PerceptionState:
        """The first perceived state that includes command ``cid``'s placement (a frame after its result)."""
        deadline = time.monotonic() + self.state_timeout
        refused: list[str] = []
        while time.monotonic() < deadline:
            try:
                msg = self._states.get(timeout=0.5)
            except queue.Empty:
                continue
            if msg.reasons:  # (the arm may still be over the cloth: a later frame may pass)
                refused = list(msg.reasons)
                continue
            if msg.placed >= cid:
                return msg
        if refused:
            raise StateRefused(f"no state perception trusts after command {cid} within {self.state_timeout:.0f} s: "
                               f"{'; '.join(refused)}")
        raise RobotEnvError(f"no state on {keys.perception_state(self.run, self.camera)} after the action within "
                            f"{self.state_timeout:.0f} s: is perception up?")

    def close(self) -> None:
        if self._leased:
            self.lease.close()
        for sub in self._subs:
            sub.undeclare()
        self._commands.close()
