"""One person's demonstration session: the cloth env, its camera, the episode being clicked, the dataset.

The page sends pixels; everything that decides an action happens here. A grasp pixel is lifted to the
cloth's surface with the rendered depth (the table where there is no cloth), a placement pixel meets
the table plane; `action_from_points` then finds p_g (the nearest endpoint) and δ as the paper does.
Bad clicks raise `ClickError` and change nothing. On the robot, a state perception refuses
(`common.robot.bus_env.RobotEnvError`: its reasons) is shown instead of an action: a refused start
waits for "discard" to try again, a refused state after an action ends what can be clicked of that
episode (the cloth moved to where nothing trusted says).
"""

from __future__ import annotations

import base64
import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from common.bus.messages import Transition
from common.mcaplog.dataset import append_episode, read_transitions
from common.records import EpisodeRecord, TransitionRecord
from common.robot.bus_env import RobotEnvError, StateRefused
from common.tasks import CLOTH_SIDE_M, task_spec, workspace_box
from common.tasks.workspace import ClickError, action_from_points

log = logging.getLogger(__name__)

SAME_CLICK_PX = 6.0
"""A placement clicked this close (pixels) to its grasp moves nothing: refused, not a step used up."""

GOALS = {"diagonal-fold": "fold the cloth along its diagonal: p1 onto p3 (the green triangle)",
         "axis-fold": "fold the cloth in half: p1 onto p2 and p4 onto p3 (the green half)",
         "flatten": "spread the cloth flat: cover the green square (coverage f_t ≥ 0.9)"}
"""The task's goal in words, shown on the page."""

PAPER_HUMAN = {"diagonal-fold": (93.662, 3.105, 1.000), "axis-fold": (87.741, 3.624, 2.868),
               "flatten": (87.688, 5.572, 8.291)}
"""The paper's human-demonstration table: mean reward, std, mean steps per task."""


@dataclass
class DatasetStats:
    rewards: list[float] = field(default_factory=list)
    """Final reward of each episode."""
    steps: list[int] = field(default_factory=list)

    @property
    def episodes(self) -> int:
        return len(self.rewards)

    def as_dict(self, task: str) -> dict[str, Any]:
        r = np.array(self.rewards, float)
        paper = PAPER_HUMAN[task]
        return {"episodes": self.episodes, "mean_reward": float(r.mean()) if len(r) else None,
                "std": float(r.std()) if len(r) else None,
                "mean_steps": float(np.mean(self.steps)) if self.steps else None,
                "paper": {"mean_reward": paper[0], "std": paper[1], "mean_steps": paper[2]}}


def read_stats(path: Path) -> DatasetStats:
    """Episodes, final rewards and steps of an existing dataset (empty when there is none)."""
    stats = DatasetStats()
    if not path.exists():
        return stats
    last: dict[str, Transition] = {}
    for _, tr in read_transitions(path):
        last[tr.episode] = tr
    stats.rewards = [tr.reward for tr in last.values()]
    stats.steps = [tr.step + 1 for tr in last.values()]
    return stats


def _number(x: Any) -> float | None:
    return None if x is None else float(x)


class DemoSession:
    """The env and the episode a person is demonstrating; thread-safe (one action at a time)."""

    def __init__(self, task: str, mode: str, dataset: Path, seed: int = 0, run: str = "human",
                 worker: str = "human-0", publish=None, scene=None) -> None:
        """``scene``: where the clicks act (`SimScene`, the default, or `RobotScene`)."""
        from services.demo_ui.scenes import SimScene

        self.task, self.mode, self.dataset, self.run, self.worker = task, mode, Path(dataset), run, worker
        self.spec = task_spec(task)
        self.publish = publish
        """Called with (transitions, episode) for each kept episode (the bus), or None."""
        self.scene = scene or SimScene(task, mode)
        self.env, self.model = self.scene.env, self.scene.model
        self.workspace = workspace_box()
        self.lock = threading.Lock()
        self.seed = seed
        self.stats = read_stats(self.dataset)
        self.episode_index = self.stats.episodes
        self.message = ""
        self.reset()

    # --- episode ----------------------------------------------------------------------------------

    def reset(self) -> None:
        self.transitions: list[TransitionRecord] = []
        self.ret = 0.0
        self.done = False
        self.last_action: dict[str, Any] | None = None
        self.episode_id = f"{self.worker}-s{self.seed}-{self.episode_index}"
        self.refused: str | None = None
        """Why there is no state to click on (perception refused it), or None."""
        try:
            self.state, info = self.env.reset(seed=self.seed)
        except RobotEnvError as e:
            self.state = self.start_state = None
            self.info = {"e_t": None, "f_t": None}
            self.refused = f"{self.scene.where}: no trusted start state: {e}"
            self.message = f"{self.refused} — press discard to try again"
            log.warning(self.refused)
        else:
            self.start_state = self.state.copy()
            self.info = info
        self._render()

    def _render(self) -> None:
        self.rgb: np.ndarray
        self.depth: np.ndarray | None
        self.rgb, self.depth = self.scene.frame()

    def grasp_point(self, uv: np.ndarray) -> np.ndarray:
        """The cloth's surface under a pixel (its top layer), or the table where there is no cloth."""
        u, v = int(round(uv[0])), int(round(uv[1]))
        near = self.model.surface_depth(self.depth)[v, u] if self.depth is not None else np.nan
        table = self.model.plane_point(uv[None])[0]
        if not np.isfinite(near):
            return table
        point = self.model.deproject(uv[None], np.array([near]))[0]
        return point if point[2] > 0.001 else table

    def _check_pixel(self, name: str, uv: Any) -> np.ndarray:
        try:
            uv = np.asarray(uv, np.float64).reshape(2)
        except (TypeError, ValueError):
            raise ClickError(f"the {name} click must be two pixel coordinates [u, v]") from None
        if not np.isfinite(uv).all():
            raise ClickError(f"the {name} click is not a finite pixel")
        w, h = self.model.width, self.model.height
        if not (0 <= uv[0] <= w - 1 and 0 <= uv[1] <= h - 1):
            raise ClickError(f"the {name} click lies outside the camera image: click on the image")
        table = self.model.plane_point(uv[None])[0]
        lo, hi = self.workspace
        if not np.isfinite(table).all() or (table[:2] < lo[:2]).any() or (table[:2] > hi[:2]).any():
            raise ClickError(f"the {name} click lies outside the table workspace the robot can reach (the dashed "
                             "box): click inside it")
        return uv

    def check_grasp(self, grasp_uv: Any) -> dict[str, Any]:
        """Whether a grasp click can start an action (asked at the first click, so that a bad grasp is
        refused before a placement is clicked); ClickError saying why not. Changes nothing."""
        with self.lock:
            if self.refused is not None:
                raise ClickError(f"{self.refused}; discard the episode to try again")
            if self.done:
                raise ClickError("the episode has ended: keep or discard it first")
            grasp = self.grasp_point(self._check_pixel("grasp", grasp_uv))
            ends = self.env.endpoints(self.state)
            action = action_from_points(ends, grasp, ends[0], self.workspace)  # (the placement is not asked yet)
            return {"ok": True, "p_g": int(action["p_g"])}

    def act(self, grasp_uv: Any, place_uv: Any) -> dict[str, Any]:
        """Carry out the grasp and placement clicked; ClickError (nothing changes) for a bad click."""
        with self.lock:
            if self.refused is not None:
                raise ClickError(f"{self.refused}; discard the episode to try again")
            if self.done:
                raise ClickError("the episode has ended: keep or discard it first")
            g_uv, p_uv = self._check_pixel("grasp", grasp_uv), self._check_pixel("placement", place_uv)
            if np.linalg.norm(g_uv - p_uv) < SAME_CLICK_PX:
                raise ClickError("the placement was clicked on the grasp point: click where the grasped point "
                                 "should go")
            grasp = self.grasp_point(g_uv)
            place = self.model.plane_point(p_uv[None])[0]
            action = action_from_points(self.env.endpoints(self.state), grasp, place, self.workspace)
            try:
                next_state, r, done, truncated, info = self.env.step(action)
            except RobotEnvError as e:  # the robot refused, or perception does not trust what it sees now
                self.message = f"{self.scene.where}: {e}"
                if isinstance(e, StateRefused):  # the cloth moved; nothing trusted says where to
                    self.refused = f"{self.scene.where}: no trusted state after the action: {e}"
                    self.message = f"{self.refused} — discard the episode"
                log.warning(self.message)
                self._render()
                return {"ok": False, "message": self.message}
            except RuntimeError as e:  # the robot's gateway or perception did not answer
                self.message = f"{self.scene.where}: {e}"
                log.warning(self.message)
                return {"ok": False, "message": self.message}
            if truncated:
                self.message = f"the simulation failed ({info.get('error', 'truncated')}); the episode is discarded"
                log.warning("%s: %s", self.episode_id, self.message)
                self.seed += 1
                self.reset()
                return {"ok": False, "message": self.message}
            self.transitions.append(TransitionRecord.of_step(self.task, self.episode_id, len(self.transitions),
                                                             self.state, action, r, next_state, done, info))
            self.ret += float(r)
            self.state, self.info, self.done = next_state, info, bool(done)
            self.last_action = {"p_g": int(action["p_g"]), "grasp_uv": g_uv.tolist(), "place_uv": p_uv.tolist(),
                                "delta": np.round(action["delta"], 4).tolist(), "p_p": np.round(action["p_p"], 4).tolist()}
            self.message = (f"episode over: final reward {r:.1f}; keep or discard it" if done else
                            f"p{action['p_g'] + 1} moved: reward {r:+.1f}")
            self._render()
            return {"ok": True, "message": self.message}

    def keep(self) -> dict[str, Any]:
        """Append the finished episode to the dataset (and publish it), then start the next one."""
        with self.lock:
            if not self.done or not self.transitions:
                raise ClickError("only a finished episode can be kept")
            last = self.transitions[-1]
            summary = EpisodeRecord.of_steps(self.mode, self.transitions, self.ret, self.seed)
            append_episode(self.dataset, self.transitions, summary, run=self.run, worker=self.worker, metadata={
                "task": self.task, "mode": self.mode, "policy": "human", "source": "hgcr demo-ui"})
            if self.publish is not None:
                self.publish(list(self.transitions), summary)
            self.stats.rewards.append(last.reward)
            self.stats.steps.append(len(self.transitions))
            self.message = f"kept {self.episode_id} (final reward {last.reward:.1f}) in {self.dataset}"
            log.info(self.message)
            self.episode_index += 1
            self.seed += 1
            self.reset()
            return {"ok": True, "message": self.message}

    def discard(self) -> dict[str, Any]:
        """Drop the current episode (finished or not) and start the next one; the dataset is untouched."""
        with self.lock:
            self.message = f"discarded {self.episode_id}"
            self.seed += 1
            self.reset()
            return {"ok": True, "message": self.message}

    # --- what the page draws ----------------------------------------------------------------------

    def goal_shape(self) -> np.ndarray:
        """The task's goal outline on the table (M, 3), from the episode's start state."""
        if self.start_state is None:
            raise RuntimeError("no episode yet: the goal is drawn from its start state")
        ends = self.spec.endpoints_of(self.start_state)
        if self.task == "diagonal-fold":  # the triangle p2, p3, p4: p1 lies on p3
            return ends[[1, 2, 3]]
        if self.task == "axis-fold":  # the half p2, p3 with the crease through the edges' middles
            return np.stack([(ends[0] + ends[1]) / 2, ends[1], ends[2], (ends[3] + ends[2]) / 2])
        centre = self.start_state[24:27]
        h = CLOTH_SIDE_M / 2
        return np.array([[centre[0] + sx * h, centre[1] + sy * h, 0.0] for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])

    def view(self) -> dict[str, Any]:
        """Everything the page shows, as JSON: the image, overlays in pixels, the numbers."""
        with self.lock:
            ok, png = cv2.imencode(".png", cv2.cvtColor(self.rgb, cv2.COLOR_RGB2BGR))
            px = lambda p: np.round(self.model.project(np.asarray(p, float).reshape(-1, 3)), 1).tolist()  # noqa: E731
            trusted = self.state is not None and self.start_state is not None
            ends = self.env.endpoints(self.state) if trusted else np.zeros((0, 3))
            lo, hi = self.workspace
            box = [[lo[0], lo[1], 0], [hi[0], lo[1], 0], [hi[0], hi[1], 0], [lo[0], hi[1], 0]]
            final = self.transitions[-1].reward if self.done and self.transitions else None
            return {
                "op": "view", "task": self.task, "goal_text": GOALS[self.task], "mode": self.mode,
                "episode": self.episode_id,
                "image": "data:image/png;base64," + base64.b64encode(png.tobytes()).decode(),
                "width": self.model.width, "height": self.model.height, "where": self.scene.where,
                "endpoints": px(ends) if trusted else [],
                "centre": px(self.state[24:27])[0] if trusted and self.task == "flatten" else None,
                "goal": px(self.goal_shape()) if trusted else [], "workspace": px(box),
                "step": len(self.transitions), "t_max": self.env.t_max,
                "e_t": _number(self.info.get("e_t")), "f_t": _number(self.info.get("f_t")),
                "refused": self.refused,
                "reward_so_far": round(self.ret, 3), "done": self.done, "final_reward": final,
                "last_action": self.last_action, "message": self.message,
                "dataset": str(self.dataset), "stats": self.stats.as_dict(self.task)}

    def close(self) -> None:
        self.scene.close()
