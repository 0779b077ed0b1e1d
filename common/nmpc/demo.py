"""Algorithm 2: NMPC demonstrations executed in the cloth env.

Each control cycle re-synchronises the model from the simulated mesh (each model particle is the mesh
node nearest its place on the flat cloth), solves the NMPC from there at rest, maps U*_t to one
grasp-and-place (p_g, δ, p_p) and executes it in the env. An episode ends when the task stops moving,
|e_t − e_{t−1}| ≤ 0.01 for the folds or |f_t − f_{t−1}| ≤ 0.01 for flattening, when the NMPC has
nothing worth a grasp left (then after one action that holds the cloth as it is), or at a step cap;
the last transition then carries the decisive reward, and the episode is kept when it is ≥ r_ts
(`DemoConfig.stop` False: no stopping rule, the episode runs as a test episode does). An
Ipopt failure or a physics failure discards the episode and says why. `DemoConfig.for_task` has the
measured settings of each task.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np

from common.nmpc.mapping import TIE_TOL, MappedAction, map_action
from common.nmpc.model import ModelParams, SpringMass, flat_grid
from common.nmpc.problem import NMPC, NMPCConfig, Solution, SolveError
from common.records import EpisodeRecord, TransitionRecord
from common.sim import cloth
from common.sim.env import ClothEnv
from common.tasks import DELTA_MAX
from common.tasks.workspace import outward, support_deficit

log = logging.getLogger(__name__)

HELD_RULES = ("unmoved", "still-half")
"""The values of `DemoConfig.held`."""
GRASP_RULES = ("force", "deficit")
"""The values of `DemoConfig.grasp`."""
DELTA_RULES = ("forces", "zero")
"""The values of `DemoConfig.delta_rule`."""

PLACEMENT_RULES = ("forces", "outward")
"""The values of `DemoConfig.placement`."""

R_TS = {"diagonal-fold": 80.0, "axis-fold": 70.0, "flatten": 60.0}
"""r_ts: the decisive reward an episode needs to be kept (the paper names the threshold, not its
value; docs/nmpc.md shows the reward distributions these cut)."""


@dataclass(frozen=True)
class DemoConfig:
    model: ModelParams = field(default_factory=ModelParams)
    nmpc: NMPCConfig = field(default_factory=NMPCConfig)
    stop_tol: float = 0.01
    """The stopping rule's threshold on |e_t − e_{t−1}| (|f_t − f_{t−1}| for flattening)."""
    max_steps: int = 15
    """Cap on actions per episode, for episodes that never settle."""
    r_ts: float | None = None
    """Keep threshold; None: the task's `R_TS`."""
    held_factor: float = 30.0
    """ρ_i multiplier for held particles (see `Demonstrator`)."""
    held: str = "unmoved"
    """Which particles are held: "unmoved", every one still where the episode found it, or
    "still-half", those of them on the half a fold leaves in place (`still_half`)."""
    overshoot: float = 0.0
    """How far (m) p_p is carried beyond the predicted x*^{i_max}_{t+1}, along the move: the released
    cloth springs back, and the 6 × 6 model's prediction falls short of where the mesh must go."""
    moved_tol: float = 0.02
    """A particle counts as moved once it is this far (m) from its place at the episode's start."""
    min_force: float = 2.5
    """|u*^{i_max}| (N) below which the NMPC has nothing worth a grasp: the episode ends there."""
    grasp: str = "force"
    """Which endpoint p_g is: "force", the one whose particles carry the largest optimal force (the
    paper's mapping, which the whole mesh decides), or "deficit" (flattening only), the octagon point
    furthest inside the flat square's reach (`support_deficit`), a choice the 28-d state determines;
    the forces then pick the particle near it and where it goes (docs/nmpc.md, "Grasp rule")."""
    delta_rule: str = "forces"
    """Where on the cloth the gripper closes: "forces", the paper's mapping (the particle with the
    largest force near p_g, δ = x^{i_max}_t − p_vertex), or "zero", on the endpoint itself (δ = 0): the
    particle moved is then the one a gripper there takes (on a cloth with layers, of the top one), and
    the forces choose only where it goes (p_p = p_vertex + x*_{t+1} − x_t of that particle). With "zero"
    the grasp is what the state shows; the NMPC's δ follows layers it does not (docs/nmpc.md). With
    "zero" and grasp "force", p_g is the endpoint whose taken particle carries the largest force: the
    paper's rule among the particles a δ of zero can move."""
    deficit_choices: int = 1
    """With grasp "deficit" and delta_rule "zero": p_g is the endpoint whose taken particle carries the
    largest force among this many octagon points of largest support deficit. 1 is the deficit's own
    point; 8 is grasp "force". Between the two, the state narrows the choice and the forces make it
    (docs/nmpc.md, "Grasp rule")."""
    placement: str = "forces"
    """Where the grasped particle goes: "forces", where the optimal forces carry it (the paper's p_p =
    x*_{t+1}), or "outward" (flattening only), along the grasped octagon point's outward direction
    (`outward`), as far as the forces carry it that way: the forces choose the length, the state the
    direction. A δ = 0 clone misses the forces' direction on new states by 15–26 cm (docs/training.md,
    "What limits flattening"); ``overshoot`` is then added along the same direction."""
    stop: bool = True
    """End an episode by the rules above (settled, nothing worth a grasp, or the step cap). False: act
    until the env ends it (the task complete or t_m actions), as a policy is tested, whatever
    `max_steps` says. On a cloth where one action may leave f unchanged and the next still flatten
    it, the settling rule ends episodes that would have succeeded (docs/nmpc.md, "Acting until the
    env ends")."""
    hold_at_end: bool = True
    """When the NMPC has nothing left worth a grasp, end with one action that leaves the cloth as it
    is (`Demonstrator.hold_action`) rather than with no action: a policy must act in every step of
    its episode, and without this its demonstrations never show a finished cloth (docs/nmpc.md)."""

    @classmethod
    def for_task(cls, task: str) -> DemoConfig:
        """The measured settings of a task (docs/nmpc.md has the runs behind each)."""
        if task == "diagonal-fold":  # one action carries p1 across the diagonal onto p3
            return cls(model=ModelParams(dt=0.015, table_c=0.25), held="still-half", overshoot=0.02)
        if task == "axis-fold":  # one action carries each corner of the moving half across
            return cls(held="still-half", overshoot=0.02)
        if task == "flatten":
            return cls(overshoot=0.04)
        return cls()


def still_half(task: str, n: int) -> np.ndarray:
    """Mask of the particles a fold leaves where they are: the side of the fold line that p3 lies on
    (diagonal fold: r + c ≥ n − 1) or p2 and p3 (axis fold: c ≥ (n − 1)/2), the line included; none
    for flattening."""
    r, c = np.divmod(np.arange(n * n), n)
    if task == "diagonal-fold":
        return r + c >= n - 1
    if task == "axis-fold":
        return 2 * c >= n - 1
    return np.zeros(n * n, bool)


def particle_nodes(n: int, mesh_n: int, side: float) -> np.ndarray:
    """For each of the n x n model particles, the index of the mesh node nearest its flat position."""
    model, mesh = flat_grid(n, side), cloth.grid_vertices(mesh_n, side)
    return np.argmin(np.linalg.norm(model[:, None, :2] - mesh[None, :, :2], axis=2), axis=1)


@dataclass
class Step:
    """What one control cycle decided, for logs and statistics."""

    solution: Solution
    mapped: MappedAction
    rho: np.ndarray
    """The per-particle force weights ρ_i of this solve."""


class Demonstrator:
    """The NMPC policy for one env: built once per task, re-solved every action."""

    def __init__(self, env: ClothEnv, config: DemoConfig = DemoConfig()) -> None:
        world = env.world.config
        n = config.model.n
        self.env, self.config = env, config
        self.index = particle_nodes(n, world.n, world.side)
        params = replace(config.model, table_z=world.margin)
        self.model = SpringMass(cloth.grid_vertices(world.n, world.side)[self.index], params)
        self.nmpc = NMPC(self.model, env.task, env.workspace, config.nmpc, side=world.side)
        self.last: Step | None = None
        self._start: np.ndarray | None = None
        if config.held not in HELD_RULES:
            raise ValueError(f"held must be 'unmoved' or 'still-half', not {config.held!r}")
        if config.grasp not in GRASP_RULES:
            raise ValueError(f"grasp must be 'force' or 'deficit', not {config.grasp!r}")
        if config.delta_rule not in DELTA_RULES:
            raise ValueError(f"delta_rule must be 'forces' or 'zero', not {config.delta_rule!r}")
        if not 1 <= config.deficit_choices <= 8:
            raise ValueError(f"deficit_choices must be 1–8 (of the octagon's points), not {config.deficit_choices}")
        if config.deficit_choices > 1 and (config.grasp != "deficit" or config.delta_rule != "zero"):
            raise ValueError("deficit_choices > 1 chooses among the taken particles of δ = 0: it needs grasp "
                             f"'deficit' and delta_rule 'zero', not {config.grasp!r} and {config.delta_rule!r}")
        if config.placement not in PLACEMENT_RULES:
            raise ValueError(f"placement must be 'forces' or 'outward', not {config.placement!r}")
        if config.placement == "outward" and env.task != "flatten":
            raise ValueError(f"placement 'outward' pulls a flattening octagon point outward; {env.task} folds")
        if config.grasp == "deficit" and env.task != "flatten":
            raise ValueError(f"grasp 'deficit' is a rule on the flattening octagon; {env.task} has corners")
        self._still = still_half(env.task, n)
        # for each mesh node, the model particle nearest it on the flat cloth (the particle it is part of)
        self._particle_of = np.argmin(np.linalg.norm(cloth.grid_vertices(world.n, world.side)[:, None, :2]
                                                     - flat_grid(n, world.side)[None, :, :2], axis=2), axis=1)
        self._moved_last: int | None = None

    def particles(self) -> np.ndarray:
        """X_t: the model's particles read from the simulated mesh."""
        return self.env.world.nodes()[self.index]

    def graspable(self) -> np.ndarray:
        """Which particles a gripper descending on them would close on. With PyBullet's cloth (layers
        pass through each other) every one; on a cloth with layers not those under another layer,
        whose grasp would take the layer above instead."""
        nodes = self.env.world.nodes()
        return np.array([self.env.world.pick_node(nodes[i], nodes) == i for i in self.index])

    def taken_particles(self, ends: np.ndarray, x_t: np.ndarray) -> np.ndarray:
        """For each endpoint, the model particle a gripper closing there (δ = 0) moves: that of the node
        it takes (on a cloth with layers, the top one), or the particle nearest the endpoint where no
        node is within the gripper's reach."""
        nodes = self.env.world.nodes()
        out = []
        for p in ends:
            node = self.env.world.pick_node(p, nodes)
            out.append(int(self._particle_of[node]) if node is not None
                       else int(np.argmin(np.linalg.norm(x_t[:, :2] - p[:2], axis=1))))
        return np.array(out)

    def reset(self) -> None:
        self.nmpc.reset()
        self.last = None
        self._start = None
        self._moved_last = None

    def begin(self) -> None:
        """A new episode starts on the env's cloth as it is now: what counts as moved is measured from
        here, even when the first action this demonstrator takes comes later (a `Teacher` round)."""
        self.reset()
        self._start = self.particles()

    def __call__(self, env: ClothEnv, state: np.ndarray, t: int) -> dict | None:
        """The action for state ``state`` (the rollout Policy signature), or None when the largest
        force the mapping may use is below `DemoConfig.min_force`. Raises SolveError."""
        x_t = self.particles()
        v_t = np.zeros_like(x_t)
        if self._start is None:
            self._start = x_t.copy()
        moved = np.linalg.norm(x_t - self._start, axis=1) > self.config.moved_tol
        held = ~moved & (self._still if self.config.held == "still-half" else True)
        rho = self.config.nmpc.force_weight * np.where(held, self.config.held_factor, 1.0)
        sol = self.nmpc.solve(x_t, v_t, rho)
        # X*_{t+1} = f(X_t, U*_t) (or the state `place_step` model steps ahead)
        x_next = self.model.simulate(x_t, v_t, sol.u[: self.config.nmpc.place_step])[0][-1]
        ends = env.endpoints(state)
        graspable = self.graspable()
        mapped = map_action(x_t, sol.u[0], x_next, ends, self.model.neighbours, DELTA_MAX, graspable=graspable)
        worth = float(np.linalg.norm(sol.u[0][mapped.i_max]))  # the largest usable force, whichever rule grasps
        if self.config.grasp == "deficit":
            try:
                mapped = map_action(x_t, sol.u[0], x_next, ends, self.model.neighbours, DELTA_MAX,
                                    endpoint=int(np.argmax(support_deficit(state))), graspable=graspable)
            except ValueError:  # no particle within δ's reach of that point: the paper's mapping's choice
                log.debug("no particle within reach of the deficit endpoint; grasping by force")
        grasp_at = x_t[mapped.i_max]
        if self.config.delta_rule == "zero":
            taken = self.taken_particles(ends, x_t)
            if self.config.grasp == "deficit":  # the points of largest deficit, the largest first
                choices = np.argsort(-support_deficit(state), kind="stable")[: self.config.deficit_choices]
            else:
                choices = np.arange(len(ends))
            # the paper's rule among the particles δ = 0 can move: the largest force (ties: the first choice)
            force = np.linalg.norm(sol.u[0][taken[choices]], axis=1)
            k = int(np.flatnonzero(force >= (1.0 - TIE_TOL) * force.max())[0])
            p_g = int(choices[k])
            if self.config.grasp == "force":
                worth = float(force[k])
            grasp_at, j = ends[p_g], int(taken[p_g])
            mapped = MappedAction(p_g=p_g, delta=np.zeros(3), p_p=x_next[j] + (grasp_at - x_t[j]), i_max=j,
                                  candidates=taken)
        lo, hi = env.workspace
        move = mapped.p_p[:2] - grasp_at[:2]
        if self.config.placement == "outward":  # the forces' reach along the point's own direction
            n = outward(state, np.asarray(mapped.p_g), len(ends))
            move = (max(float(move @ n), 0.0) + self.config.overshoot) * n
            mapped = replace(mapped, p_p=np.r_[grasp_at[:2] + move, mapped.p_p[2]])
        elif self.config.overshoot > 0 and np.linalg.norm(move) > 1e-6:
            mapped = replace(mapped, p_p=mapped.p_p + np.r_[self.config.overshoot * move / np.linalg.norm(move), 0.0])
        mapped = replace(mapped, p_p=np.clip(mapped.p_p, lo, hi),
                         delta=np.clip(mapped.delta, -DELTA_MAX, DELTA_MAX))
        self.last = Step(sol, mapped, rho)
        if worth < self.config.min_force and self.config.stop:
            return None
        self._moved_last = mapped.i_max
        return mapped.as_action()

    def hold_action(self, env: ClothEnv, state: np.ndarray) -> dict:
        """The paper's mapping with U = 0: the particle the last action moved, grasped from its
        nearest endpoint and placed where it lies (x*_{t+1} = x_t for a cloth at rest)."""
        if self._moved_last is None:
            raise RuntimeError("hold_action before any action")
        x_i = self.particles()[self._moved_last]
        ends = env.endpoints(state)
        p_g = int(np.argmin(np.linalg.norm(ends - x_i, axis=1)))
        lo, hi = env.workspace
        return {"p_g": p_g, "delta": np.clip(x_i - ends[p_g], -DELTA_MAX, DELTA_MAX).astype(np.float32),
                "p_p": np.clip(x_i, lo, hi).astype(np.float32)}


class Teacher:
    """The demonstrator as `common.algo.loop.Teacher`: it takes over an episode wherever the agent's
    actions left the cloth and acts until the env ends it (``stop`` off, as a policy is tested)."""

    def __init__(self, env: ClothEnv, config: DemoConfig) -> None:
        self.env, self.demo = env, Demonstrator(env, replace(config, stop=False))
        self.r_ts = R_TS[env.task] if config.r_ts is None else float(config.r_ts)
        self.max_actions = env.t_max
        self.failure = ""
        """Why the last call returned None ('' after an action)."""

    def begin(self) -> None:
        self.demo.begin()

    def __call__(self, state: np.ndarray, t: int) -> dict | None:
        self.failure = ""
        try:
            return self.demo(self.env, state, t)
        except SolveError as e:
            self.failure = f"ipopt: {e.status}"
            log.info("teacher: no action at step %d (%s)", t, self.failure)
            return None


def run_takeover_episode(env: ClothEnv, teacher: Teacher, act: Callable[[np.ndarray, int], dict], episode_id: str,
                         handover: int, seed: int | None = None) -> DemoEpisode:
    """A demonstration from a state a policy reached (a teacher round of the pipeline's NMPC worker):
    ``act`` takes the first ``handover`` actions, then the teacher acts until the env ends the
    episode. Its transitions are the teacher's steps only, numbered from ``handover`` (what D_demo may
    hold: the policy's own steps are the actors' to send); kept when the final reward reaches the
    teacher's r_ts. An episode the policy ends before the handover has nothing to teach (failure
    "done before the handover")."""
    if handover < 1:
        raise ValueError(f"handover {handover} must be ≥ 1 (0 is an ordinary demonstration)")
    state, info = env.reset(seed=seed)
    teacher.begin()
    out = DemoEpisode([], None, [], [])
    done = truncated = False
    t = 0
    while t < handover and not (done or truncated):
        state, _, done, truncated, info = env.step(act(state, t))
        t += 1
    if truncated:
        out.failure = _sim_failure(info)
        return out
    if done:
        out.failure = "done before the handover"
        return out
    ret = 0.0
    while not (done or truncated):
        action = teacher(state, t)
        last = teacher.demo.last
        if last is not None:
            out.solve_seconds.append(last.solution.seconds)
            out.iterations.append(last.solution.iterations)
        if action is None:
            out.failure = teacher.failure
            return out
        next_state, r, done, truncated, info = env.step(action)
        if truncated:
            out.failure = _sim_failure(info)
            return out
        out.transitions.append(_transition(env, episode_id, t, state, action, r, next_state, done, info))
        ret += r
        state, t = next_state, t + 1
    return _finish(out, env, ret, teacher.r_ts, seed)


@dataclass
class DemoEpisode:
    transitions: list[TransitionRecord]
    summary: EpisodeRecord | None
    """None when the episode was discarded for a failure."""
    solve_seconds: list[float]
    iterations: list[int]
    failure: str = ""
    """'' or 'ipopt: <status>' or 'simulation: <error>'."""
    final_reward: float = float("nan")
    kept: bool = False


def _sim_failure(info: dict) -> str:
    """Why a step the env truncated discards its episode."""
    return "simulation: " + str(info.get("error", "truncated"))[:60]


def _transition(env: ClothEnv, episode_id: str, t: int, state: np.ndarray, action: dict, r: float,
                next_state: np.ndarray, done: bool, info: dict) -> TransitionRecord:
    """One NMPC step as the transition a demonstration holds."""
    return TransitionRecord.of_step(env.task, episode_id, t, state, action, r, next_state, done, info)


def _finish(out: DemoEpisode, env: ClothEnv, ret: float, r_ts: float, seed: int | None) -> DemoEpisode:
    """Algorithm 2's keep rule on a finished episode (its final reward against r_ts) and its summary."""
    last = out.transitions[-1]
    out.final_reward, out.kept = last.reward, last.reward >= r_ts
    out.summary = EpisodeRecord.of_steps(env.mode, out.transitions, ret, seed)
    return out


def run_demo_episode(env: ClothEnv, demo: Demonstrator, episode_id: str, seed: int | None = None) -> DemoEpisode:
    """One episode of Algorithm 2's inner loop; see the module docstring."""
    cfg = demo.config
    r_ts = R_TS[env.task] if cfg.r_ts is None else cfg.r_ts
    state, info = env.reset(seed=seed)
    demo.reset()
    prev = info["f_t"] if env.task == "flatten" else info["e_t"]
    out = DemoEpisode([], None, [], [])
    ret = 0.0
    for t in range(cfg.max_steps if cfg.stop else env.t_max):
        try:
            action = demo(env, state, t)
        except SolveError as e:
            if e.solution is not None:
                out.solve_seconds.append(e.solution.seconds)
                out.iterations.append(e.solution.iterations)
            out.failure = f"ipopt: {e.status}"
            log.warning("episode %s discarded at step %d: %s", episode_id, t, out.failure)
            return out
        assert demo.last is not None  # set by every call that returns
        out.solve_seconds.append(demo.last.solution.seconds)
        out.iterations.append(demo.last.solution.iterations)
        last_step = False
        if action is None:  # the NMPC is done
            if not out.transitions:
                out.failure = "nmpc: nothing to do at the start"
                return out
            if not cfg.hold_at_end:  # the previous step was the last one
                last, final = out.transitions[-1], env.terminal_reward()
                ret += final - last.reward
                last.reward, last.done = final, True
                break
            action, last_step = demo.hold_action(env, state), True
        next_state, r, done, truncated, info = env.step(action)
        if truncated:
            out.failure = _sim_failure(info)
            log.warning("episode %s discarded at step %d: %s", episode_id, t, out.failure)
            return out
        now = info["f_t"] if env.task == "flatten" else info["e_t"]
        settled = abs(now - prev) <= cfg.stop_tol
        if cfg.stop and (settled or last_step or t + 1 == cfg.max_steps) and not done:
            done, r = True, env.terminal_reward()
        out.transitions.append(_transition(env, episode_id, t, state, action, r, next_state, done, info))
        ret += r
        state, prev = next_state, now
        if done:
            break
    return _finish(out, env, ret, r_ts, seed)
