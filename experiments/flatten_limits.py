"""Diagnostics behind docs/training.md, "What limits flattening": each prints one JSON line.

    python experiments/flatten_limits.py stability --sigma 0.002 --seeds 6,123,142,188,95,12,42,116
    python experiments/flatten_limits.py rule --episodes 48 --seed 0
    python experiments/flatten_limits.py rule --episodes 10 --seed 1000000 --identities --over 0.05
    python experiments/flatten_limits.py mesh-state --demos docs/results/paper-scaled/demos/flatten-nmpc.mcap
    python experiments/flatten_limits.py mesh-state --demos D1.mcap --demos D2.mcap --extra identities
    python experiments/flatten_limits.py teacher --target shape --mode challenging
    python experiments/flatten_limits.py teacher --grasp deficit
    python experiments/flatten_limits.py parts --delta zero --place rule
    python experiments/flatten_limits.py parts --jitter 0.01
    python experiments/flatten_limits.py parts --pinch 0.02
    python experiments/flatten_limits.py nodes --sigmas 0.005,0.01,0.02,0.03
    python experiments/flatten_limits.py follow --demos D1.mcap --demos D2.mcap --relative --takeover 40
    python experiments/flatten_limits.py dagger OUT --demos D1.mcap --demos D2.mcap --seed 0
    python experiments/flatten_limits.py dagger-fit OUT

- stability: is the NMPC's grasp a stable function of the cloth? The same start states solved again
  with the model's particles moved by Gaussian noise of ``sigma`` (m) in x and y.
- rule: flattening by a rule on the 28-d state alone (pull the octagon point most inside the flat
  square's support outward, 0.3 (1 − f_t) beyond it); ``--identities`` adds what the state does not
  carry, which cloth node each octagon point is: fit the flat square to the eight and pull the worst
  placed one to its fitted place.
- teacher: the NMPC demonstrator itself as the policy on the reference trainer's 10 test starts, the
  score a learner that imitated it perfectly would get; ``--grasp deficit`` grasps the octagon point
  the 28-d state's rule picks and lets the NMPC choose the particle and the placement;
  ``--min-force 0`` acts all t_m actions instead of holding once the NMPC has nothing worth a grasp.
- parts: the deficit-rule NMPC with its δ or its placement replaced by the octagon point itself and
  by a pull along the point's direction: which of the two carries its score; ``--jitter`` adds noise
  to its δ: how precisely δ must be chosen.
- nodes: how often a δ that far off closes the gripper on another cloth node, and how far in the mesh.
- mesh-state: HGCR-DDPG (2 × 64, λ_bc 10,000, seed 0, 20 pre-training rounds and one epoch) from an
  NMPC dataset replayed with more in the state: the whole mesh (every node's x, y from the contour
  centre), or with ``--extra identities`` each octagon point's place (u, v) on the flat cloth, what a
  printed pattern would let a camera read, or with ``--extra heights`` the cloth's height around each
  octagon point (its layers, what a depth image shows); ``--extra none`` runs the 28-d state through the same code.
  The replay needs datasets made on a machine whose simulator gives the same cloth (docs/sim.md).
- follow: behaviour cloning, then the greedy policy from the demonstrations' own starts (does it
  follow them?); ``--takeover`` adds NMPC episodes from the states the policy reaches.
- dagger: that loop over several rounds, resumable, with each round's agent, test rewards and kept
  NMPC episodes written under OUT as they finish; dagger-fit: how well each round's agent reproduces
  the NMPC on the states it was trained on and on new ones.
"""

from __future__ import annotations

import json
import os
import time
from collections import OrderedDict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import typer

from common.sim import cloth, geometry
from common.sim.env import DELTA_MAX, ClothEnv
from common.tasks.workspace import support_deficit

if TYPE_CHECKING:
    from common.nmpc.demo import Demonstrator

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)


def _act(demo: Demonstrator, env: ClothEnv, state: np.ndarray, t: int) -> dict:
    """The NMPC's action; these studies only run it while it has one."""
    action = demo(env, state, t)
    if action is None:
        raise RuntimeError(f"the NMPC ended the episode at step {t}: nothing left worth a grasp")
    return action


def rule_action(env: ClothEnv, state: np.ndarray, identities: bool, over: float | None) -> dict:
    ends = state[:24].reshape(8, 3).astype(np.float64)
    lo, hi = env.workspace
    if identities:
        nodes = env.world.nodes()
        idx = geometry.octagon(nodes[:, :2])  # the state's endpoints as cloth nodes
        flat = cloth.grid_vertices(env.world.config.n, env.world.config.side)[idx, :2]
        first = np.unique(idx, return_index=True)[1]
        fitted = np.full((8, 2), np.nan)
        fitted[first] = geometry.fit_rigid(flat[first], ends[first, :2])
        err = np.nan_to_num(np.linalg.norm(fitted - ends[:, :2], axis=1), nan=-1.0)
        i = int(np.argmax(err))
        away = fitted[i] - ends[i, :2]
        goal = fitted[i] + (0.05 if over is None else over) * away / max(np.linalg.norm(away), 1e-9)
    else:
        deficit = support_deficit(state)
        i = int(np.argmax(deficit))
        beyond = 0.3 * (1.0 - float(state[-1])) if over is None else over
        goal = ends[i, :2] + (deficit[i] + beyond) * geometry.OCTAGON_DIRECTIONS[i]
    goal = np.clip(goal, lo[:2], hi[:2])
    return {"p_g": i, "delta": np.zeros(3, np.float32), "p_p": np.array([goal[0], goal[1], 0.0], np.float32)}


@app.command()
def rule(episodes: int = 48, seed: int = 0, identities: bool = False, over: float | None = None) -> None:
    """Flatten by a rule on the 28-d state (--identities: and the octagon points' cloth nodes)."""
    from common.sim.rollout import run_episode

    env = ClothEnv("flatten", "simple")
    runs = [run_episode(env, lambda e, s, t: rule_action(e, s, identities, over), f"rule-{seed + k}", seed=seed + k)
            for k in range(episodes)]
    env.close()
    finals = [r.transitions[-1].reward for r in runs]
    totals, fs, steps = [r.summary.ret for r in runs], [r.summary.f_t for r in runs], [r.summary.steps for r in runs]
    print(json.dumps({"rule": "identities" if identities else "state", "episodes": episodes, "seed": seed,
                      "final": [round(float(np.mean(finals)), 1), round(float(np.std(finals)), 1)],
                      "total": [round(float(np.mean(totals)), 1), round(float(np.std(totals)), 1)],
                      "f_t": round(float(np.mean(fs)), 3), "actions": round(float(np.mean(steps)), 2)}))


@app.command()
def teacher(target: str = "square", mode: str = "simple", episodes: int = 10, seed: int = 1_000_000,
            grasp: str = "force", min_force: float = 2.5) -> None:
    """The NMPC demonstrator as the policy on the reference trainer's test starts (seeds seed + j,
    t_m of the mode, no stopping rule; once it has nothing worth a grasp it holds): what a learner
    imitating it could reach."""
    from dataclasses import replace

    from common.nmpc.demo import DemoConfig, Demonstrator
    from common.nmpc.problem import as_flatten_target
    from common.sim.rollout import run_episode

    base = DemoConfig.for_task("flatten")
    env = ClothEnv("flatten", mode)
    demo = Demonstrator(env, replace(base, nmpc=replace(base.nmpc, flatten_target=as_flatten_target(target)), grasp=grasp,
                                     min_force=min_force))

    def policy(e: ClothEnv, state: np.ndarray, t: int) -> dict:
        if t == 0:
            demo.reset()
        action = demo(e, state, t)
        return demo.hold_action(e, state) if action is None else action

    runs = [run_episode(env, policy, f"teacher-{seed + j}", seed=seed + j) for j in range(episodes)]
    env.close()
    totals, finals = [r.summary.ret for r in runs], [r.transitions[-1].reward for r in runs]
    print(json.dumps({"target": target, "grasp": grasp, "min_force": min_force, "mode": mode, "episodes": episodes,
                      "seed": seed,
                      "total": round(float(np.mean(totals)), 1), "total_std": round(float(np.std(totals)), 1),
                      "final": round(float(np.mean(finals)), 1),
                      "actions": round(float(np.mean([r.summary.steps for r in runs])), 2)}))


def _deficit_nmpc(pinch: float = 0.0) -> tuple[ClothEnv, Demonstrator]:
    """A flattening env (its grasp holding the nodes within ``pinch`` m too) and the deficit-rule
    NMPC acting all t_m (no hold once forces are small)."""
    from dataclasses import replace

    from common.nmpc.demo import DemoConfig, Demonstrator
    from common.sim.engine import SimConfig

    env = ClothEnv("flatten", "simple", sim=replace(SimConfig.for_task("flatten"), pinch_radius=pinch))
    return env, Demonstrator(env, replace(DemoConfig.for_task("flatten"), grasp="deficit", min_force=0.0))


@app.command()
def parts(delta: str = "nmpc", place: str = "nmpc", over: float = 0.04, inward: float = 0.03,
          jitter: float = 0.0, pinch: float = 0.0, episodes: int = 10, seed: int = 1_000_000) -> None:
    """Which part of the deficit-rule NMPC's action carries its score: its grasp point's offset δ
    (``--delta nmpc``, ``zero``: the octagon point itself, or ``inward``: ``inward`` m towards the
    cloth along the point's direction, the demonstrations' mean) and its placement (``--place nmpc``: the
    NMPC's move, carried from wherever this grasp is; ``rule``: out along the point's direction to the
    flat square's reach and ``over`` beyond). ``--jitter`` adds Gaussian noise of that std (m) to δ's x
    and y: how precisely δ must be chosen; ``--pinch`` makes the gripper hold every node within that
    distance (m) of the grasped one as well. On the trainer's test starts, acting all t_m."""
    from common.sim.rollout import run_episode

    if delta not in ("nmpc", "zero", "inward") or place not in ("nmpc", "rule"):
        raise typer.BadParameter("--delta is nmpc, zero or inward, --place nmpc or rule")
    env, demo = _deficit_nmpc(pinch)
    noise = np.random.default_rng(seed)

    def policy(e: ClothEnv, state: np.ndarray, t: int) -> dict:
        if t == 0:
            demo.reset()
        a = _act(demo, e, state, t)
        i, ends = a["p_g"], state[:24].reshape(8, 3)
        d = {"nmpc": a["delta"], "zero": np.zeros(3, np.float32),
             "inward": np.r_[-inward * geometry.OCTAGON_DIRECTIONS[i], 0.0].astype(np.float32)}[delta]
        if jitter > 0:  # within the action's bound, as a learner's δ is
            d = np.clip(d + np.r_[noise.normal(0.0, jitter, 2), 0.0], -DELTA_MAX, DELTA_MAX).astype(np.float32)
        grasp = ends[i, :2] + d[:2]
        if place == "nmpc":
            goal = grasp + (a["p_p"][:2] - (ends[i, :2] + a["delta"][:2]))
        else:
            goal = grasp + (max(float(support_deficit(state)[i]), 0.0) + over) * geometry.OCTAGON_DIRECTIONS[i]
        lo, hi = e.workspace
        goal = np.clip(goal, lo[:2], hi[:2])
        return {"p_g": i, "delta": d, "p_p": np.array([goal[0], goal[1], 0.0], np.float32)}

    runs = [run_episode(env, policy, f"parts-{seed + j}", seed=seed + j) for j in range(episodes)]
    env.close()
    totals = [r.summary.ret for r in runs]
    print(json.dumps({"delta": delta, "place": place, "over": over, "inward": inward, "jitter": jitter, "pinch": pinch,
                      "episodes": episodes, "seed": seed,
                      "total": round(float(np.mean(totals)), 1), "total_std": round(float(np.std(totals)), 1),
                      "f_t": round(float(np.mean([r.summary.f_t for r in runs])), 3)}))


@app.command()
def nodes(sigmas: str = "0.005,0.01,0.02,0.03", draws: int = 20, episodes: int = 5, seed: int = 1_000_000) -> None:
    """Along the deficit-rule NMPC's own episodes (acting all t_m), how often a δ off by Gaussian noise
    of each sigma (m, x and y) makes the gripper close on another cloth node than the NMPC's, and how
    far that node is from the NMPC's in the mesh (grid steps, the larger of row and column)."""
    from common.sim.rollout import run_episode

    env, demo = _deficit_nmpc()
    n, rng = env.world.config.n, np.random.default_rng(seed)
    found: dict[float, dict[str, list]] = {float(s): {"other": [], "steps": []} for s in sigmas.split(",")}

    def policy(e: ClothEnv, state: np.ndarray, t: int) -> dict:
        if t == 0:
            demo.reset()
        a = _act(demo, e, state, t)
        mesh = e.world.nodes()
        g = state[:24].reshape(8, 3)[a["p_g"]] + a["delta"]
        own = e.world.pick_node(g, mesh)
        for sigma, rec in found.items():
            for _ in range(draws):
                k = e.world.pick_node(g + np.r_[rng.normal(0.0, sigma, 2), 0.0], mesh)
                rec["other"].append(k != own)
                if k is not None and own is not None and k != own:
                    rec["steps"].append(int(np.abs(np.subtract(divmod(k, n), divmod(own, n))).max()))
        return a

    for j in range(episodes):
        run_episode(env, policy, f"nodes-{seed + j}", seed=seed + j)
    env.close()
    print(json.dumps({"episodes": episodes, "seed": seed, "draws": draws, "by_sigma": {
        str(s): {"other_node": round(float(np.mean(r["other"])), 3),
                 "other_at_2_or_more_steps": round(float(np.mean(np.array(r["steps"]) >= 2)), 3) if r["steps"] else None,
                 "steps_histogram": np.bincount(r["steps"]).tolist()} for s, r in found.items()}}))


@app.command()
def stability(sigma: float = 0.002, seeds: str = "6,123,142,188,95,12,42,116", repeats: int = 3) -> None:
    """Re-solve the NMPC's first action with its particles moved by noise: does the grasp change?"""
    from common.nmpc.demo import DemoConfig, Demonstrator

    env = ClothEnv("flatten", "simple", max_actions=15)
    demo = Demonstrator(env, DemoConfig.for_task("flatten"))
    read = demo.particles
    rng = np.random.default_rng(0)
    same, grasp_moved, place_moved = [], [], []
    for seed in (int(s) for s in seeds.split(",")):
        state, _ = env.reset(seed=seed)
        picks = []
        for r in range(repeats + 1):
            noisy = r > 0
            demo.particles = (  # type: ignore[method-assign]  # the measurement, perturbed
                (lambda: read() + rng.normal(0, sigma, read().shape) * [1, 1, 0]) if noisy else read)
            demo.reset()
            demo(env, state, 0)
            assert demo.last is not None
            m = demo.last.mapped
            picks.append((m.p_g, read()[m.i_max, :2], m.p_p[:2]))
        same += [p[0] == picks[0][0] for p in picks[1:]]
        grasp_moved += [float(np.linalg.norm(p[1] - picks[0][1])) for p in picks[1:]]
        place_moved += [float(np.linalg.norm(p[2] - picks[0][2])) for p in picks[1:]]
    env.close()
    print(json.dumps({"sigma_m": sigma, "states": len(seeds.split(",")), "repeats": repeats,
                      "same_p_g": round(float(np.mean(same)), 3),
                      "grasp_moved_cm": round(100 * float(np.mean(grasp_moved)), 2),
                      "p_p_moved_cm": round(100 * float(np.mean(place_moved)), 2)}))


class MeshStateEnv(ClothEnv):
    """Flattening with the whole mesh in the state: the octagon and centre, every node's x, y from the
    centre, f_t last (so `TaskSpec.endpoints_of` and `f_of` read it as they read the 28-d state)."""

    def measure(self) -> tuple[np.ndarray, float]:
        state, f_t = super().measure()
        rel = self.world.nodes()[:, :2] - state[24:26]
        return np.concatenate([state[:27], rel.ravel(), [f_t]]).astype(np.float32), f_t


class IdentityStateEnv(ClothEnv):
    """Flattening with the identity of each octagon point in the state: the 28-d state with, before
    f_t, the place (u, v) on the flat cloth of the node each point is (from the cloth's centre, m):
    what a cloth printed with a coordinate pattern would let a camera read (44-d)."""

    def measure(self) -> tuple[np.ndarray, float]:
        state, f_t = super().measure()
        idx = geometry.octagon(self.world.nodes()[:, :2])
        uv = cloth.grid_vertices(self.world.config.n, self.world.config.side)[idx, :2]  # centred on 0
        return np.concatenate([state[:27], uv.ravel(), [f_t]]).astype(np.float32), f_t


HEIGHT_OFFSETS = np.array([(dx, dy) for dx in (-0.03, 0.0, 0.03) for dy in (-0.03, 0.0, 0.03)])
"""Where around each octagon point `HeightStateEnv` samples the cloth's height (m, base frame)."""
HEIGHT_RADIUS = 0.015


class HeightStateEnv(ClothEnv):
    """Flattening with the cloth's layers near each octagon point in the state: the 28-d state with,
    before f_t, the height of the cloth's top at 9 points around each octagon point (a 3 × 3 grid of
    3 cm pitch; 0 where no cloth lies within 1.5 cm), what the camera's depth image shows (100-d)."""

    def measure(self) -> tuple[np.ndarray, float]:
        state, f_t = super().measure()
        nodes = self.world.nodes()
        ends = state[:24].reshape(8, 3)[:, :2].astype(np.float64)
        q = (ends[:, None, :] + HEIGHT_OFFSETS[None]).reshape(-1, 2)
        near = np.linalg.norm(nodes[None, :, :2] - q[:, None, :], axis=2) < HEIGHT_RADIUS
        top = np.where(near, nodes[None, :, 2], -np.inf).max(axis=1)
        heights = np.where(np.isfinite(top), top - self.world.config.margin, 0.0)
        return np.concatenate([state[:27], heights, [f_t]]).astype(np.float32), f_t


EXTRA_STATE = {"none": ClothEnv, "mesh": MeshStateEnv, "identities": IdentityStateEnv, "heights": HeightStateEnv}


@app.command("mesh-state")
def mesh_state(demos: list[str] = typer.Option(["docs/results/paper-scaled/demos/flatten-nmpc.mcap"]),
               episodes: int = 100,
               epochs: int = 1, extra: str = "mesh", depth: int = 2, width: int = 64,
               lambda_bc: float = 10000.0, seed: int = 0) -> None:
    """Train HGCR-DDPG from NMPC demonstrations replayed with more in the state: the whole mesh
    (``--extra mesh``) or each octagon point's place on the flat cloth (``--extra identities``);
    ``--extra none`` is the 28-d state through the same code. The episodes are replayed, so the
    datasets must come from a machine whose simulator gives the same cloth (PyBullet's cloth is
    deterministic on one machine, not across machines of different CPUs)."""
    import torch

    from common.algo.hgcr import HGCRDDPG
    from common.algo.loop import Schedule, train
    from common.algo.settings import AlgoSettings
    from common.tasks import task_spec

    if extra not in EXTRA_STATE:
        raise SystemExit(f"--extra must be one of {sorted(EXTRA_STATE)}, got {extra!r}")
    by_episode = load_demos(demos)
    Env = EXTRA_STATE[extra]
    env = Env("flatten", "simple", max_actions=15)
    replayed = []
    for name, trs in list(by_episode.items())[:episodes]:  # NMPC episode "nmpc-<seed>-<i>" starts at seed + i
        state, _ = env.reset(seed=episode_seed(name))
        steps = []
        for tr in trs:
            if np.abs(state[:27] - tr.state[:27]).max() > 1e-4:
                raise SystemExit(f"{name} does not replay (step {tr.step}): made by another version of the simulator")
            action = {"p_g": tr.p_g, "delta": tr.delta, "p_p": tr.p_p}
            nxt, *_ = env.step(action)
            steps.append(action | {"state": state, "reward": tr.reward, "next_state": nxt, "done": tr.done,
                                   "step": tr.step})
            state = nxt
        replayed.append(steps)
    env.close()
    torch.set_num_threads(1)
    spec = task_spec("flatten")
    agent = HGCRDDPG("1", len(replayed[0][0]["state"]), spec.endpoints, spec.action_scale(),
                     AlgoSettings(lambda_bc=lambda_bc, depth=depth, width=width).hgcr_config(), seed=seed)
    schedule = Schedule(pretrain_rounds=20, epochs=epochs, rounds_per_epoch=20, updates_per_step=spec.t_n,
                        test_episodes=10, pretrain_test_every=10)
    start = time.perf_counter()
    log = train(agent, Env("flatten", "simple"), Env("flatten", "simple"), replayed, schedule, seed=seed)
    print(json.dumps({"extra": extra, "depth": depth, "width": width, "lambda_bc": lambda_bc, "seed": seed,
                      "state_dim": len(replayed[0][0]["state"]), "episodes": len(replayed),
                      "test_rounds": [t.round for t in log.tests], "test_rewards": [round(t.mean, 1) for t in log.tests],
                      "wall_s": round(time.perf_counter() - start)}))


def episode_seed(name: str) -> int:
    """The start seed of NMPC episode "nmpc-<seed>-<i>": seed + i."""
    return sum(int(x) for x in name.split("-")[1:])


def load_demos(paths: list[str]) -> OrderedDict[str, list]:
    """Each NMPC episode's transitions, episodes in the order of their start seeds ("nmpc-<seed>-<i>":
    collection seed, then index), whatever order the files keep them in (a collection writes its
    kept episodes best first)."""
    from common.mcaplog.dataset import read_transitions

    by_episode: dict[str, list] = {}
    for path in paths:
        for _, tr in read_transitions(path):
            by_episode.setdefault(tr.episode, []).append(tr)
    order = sorted(by_episode, key=lambda name: tuple(int(x) for x in name.split("-")[1:]))
    return OrderedDict((name, sorted(by_episode[name], key=lambda t: t.step)) for name in order)


class TakeoverEnv(ClothEnv):
    """Flattening whose episodes start where a policy's first ``k(seed)`` greedy actions left the
    cloth: an NMPC episode run on it demonstrates from the states the learner reaches."""

    def __init__(self, *args, policy=None, steps=lambda seed: 1, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.policy, self.steps = policy, steps

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        state, info = super().reset(seed=seed, options=options)
        for _ in range(self.steps(seed)):
            state, _, done, truncated, info = super().step(self.policy(state))
            if done or truncated:
                break
        self._t = 0
        return state, info


def _episodes(by_episode: OrderedDict[str, list]) -> list[list[dict]]:
    """Demonstration episodes as the trainer takes them (p_p in the base frame: with the grasp frame
    the agent's action scale converts them on the way into D_demo)."""
    return [[{"state": t.state, "p_g": t.p_g, "delta": t.delta, "reward": t.reward, "next_state": t.next_state,
              "done": t.done, "step": t.step, "p_p": t.p_p} for t in trs] for trs in by_episode.values()]


def _build_agent(depth: int, width: int, lambda_bc: float, relative: bool, seed: int):
    """HGCR-DDPG for flattening; ``relative``: μ learns p_p in the grasp point's frame (the product's
    ``placement_frame = "grasp"``, `ActionScale.grasp_frame`), and acts in the base frame."""
    from common.algo.hgcr import HGCRDDPG
    from common.algo.settings import AlgoSettings
    from common.tasks import task_spec

    spec = task_spec("flatten")
    frame = "grasp" if relative else "base"
    config = AlgoSettings(lambda_bc=lambda_bc, placement_frame=frame, depth=depth, width=width).hgcr_config()
    return HGCRDDPG("1", 28, spec.endpoints, spec.action_scale(frame), config, seed=seed)


def _pretrain(demos: list[list[dict]], depth: int, width: int, lambda_bc: float, relative: bool, rounds: int,
              seed: int, tests: int = 10):
    from common.algo.loop import Schedule, train
    from common.tasks import task_spec

    spec = task_spec("flatten")
    agent = _build_agent(depth, width, lambda_bc, relative, seed)
    schedule = Schedule(pretrain_rounds=rounds, epochs=0, updates_per_step=spec.t_n, test_episodes=tests,
                        pretrain_test_every=rounds)
    log = train(agent, ClothEnv("flatten", "simple"), ClothEnv("flatten", "simple"), demos, schedule, seed=seed)
    return agent, [round(t.mean, 1) for t in log.tests]


@app.command()
def follow(demos: list[str] = typer.Option([]), episodes: int = 100, depth: int = 2, width: int = 64,
           lambda_bc: float = 10000.0, relative: bool = False, rounds: int = 20, own: int = 10,
           takeover: int = 0, iterations: int = 1, seed: int = 0, tests: int = 10) -> None:
    """Behaviour cloning of NMPC demonstrations (GABC pre-training, ``rounds`` rounds), then the greedy
    policy from the first ``own`` demonstrations' own start states: does it follow them? ``--relative``
    learns p_p as the grasp point's move in its octagon point's frame (``placement_frame = "grasp"``,
    which the trainer has taken over). ``--takeover N``: N NMPC
    episodes from where 1–3 of the policy's greedy actions left the cloth, the kept ones added to
    D_demo, and pre-training again from scratch on all of it; ``--iterations K`` repeats that with
    each new policy (DAgger's loop, with the NMPC as the expert it can query)."""
    import torch

    from common.nmpc.demo import DemoConfig, Demonstrator, run_demo_episode

    torch.set_num_threads(1)
    start = time.perf_counter()
    by_episode = OrderedDict(list(load_demos(demos).items())[:episodes])
    data = _episodes(by_episode)
    agent, rewards = _pretrain(data, depth, width, lambda_bc, relative, rounds, seed, tests)
    env = ClothEnv("flatten", "simple")
    rows: list[dict[str, Any]] = []
    for name, trs in list(by_episode.items())[:own]:
        state, _ = env.reset(seed=episode_seed(name))
        if np.abs(state - trs[0].state).max() > 1e-4:
            raise SystemExit(f"{name} does not replay: made by another version of the simulator or another CPU")
        a = agent.act(state, explore=False)  # (p_p in the base frame, whichever frame μ learnt in)
        p_p = a["p_p"]
        row = {"episode": name, "p_g_match": int(a["p_g"]) == trs[0].p_g,
               "p_p_cm": round(100 * float(np.linalg.norm(p_p[:2] - trs[0].p_p[:2])), 1),
               "delta_cm": round(100 * float(np.linalg.norm(a["delta"] - trs[0].delta)), 1)}
        f, ret, done, truncated, grasped = [round(float(state[-1]), 2)], 0.0, False, False, []
        while not (done or truncated):
            state, r, done, truncated, info = env.step(a)
            ret += r
            f.append(round(float(state[-1]), 2))
            grasped.append("skipped" if "error" in info else info.get("grasped_node"))
            a = agent.act(state, explore=False)
        rows.append(row | {"total": round(ret, 1), "f": f, "grasped": grasped,
                           "demo_f": [round(float(trs[0].state[-1]), 2)] + [round(float(t.f_t), 2) for t in trs]})
    env.close()
    out = {"episodes": len(data), "depth": depth, "width": width, "lambda_bc": lambda_bc, "relative": relative,
           "seed": seed, "test_rounds": [0, rounds], "test_rewards": rewards}
    if rows:
        out["own_starts"] = {"p_g_match": float(np.mean([float(r["p_g_match"]) for r in rows])),
                             "p_p_cm": float(np.median([float(r["p_p_cm"]) for r in rows])),
                             "total": round(float(np.mean([float(r["total"]) for r in rows])), 1), "rows": rows}
    more: list[list[dict]] = []
    for it in range(iterations if takeover else 0):
        def policy(state: np.ndarray, agent=agent) -> dict:
            return agent.act(state, explore=False)

        tenv = TakeoverEnv("flatten", "simple", max_actions=15, policy=policy, steps=lambda s: 1 + s % 3)
        demo = Demonstrator(tenv, DemoConfig.for_task("flatten"))
        kept = OrderedDict()
        for i in range(takeover):
            name = f"nmpc-{900_000 + 1000 * it}-{i}"
            result = run_demo_episode(tenv, demo, name, seed=900_000 + 1000 * it + i)
            if result.kept:
                kept[name] = result.transitions
        tenv.close()
        more += _episodes(kept)
        agent, again = _pretrain(data + more, depth, width, lambda_bc, relative, rounds, seed, tests)
        out.setdefault("takeover", []).append({"episodes": takeover, "kept": len(kept), "demos": len(data) + len(more),
                                               "test_rewards": again})
        print(json.dumps(out["takeover"][-1]), flush=True)
    out["wall_s"] = round(time.perf_counter() - start)
    print(json.dumps(out))


@app.command()
def dagger(out: Path, demos: list[str] = typer.Option([]), episodes: int = 100, iterations: int = 4,
           takeover: int = 40, policy_steps: int = 5, depth: int = 50, width: int = 16,
           lambda_bc: float = 10000.0, relative: bool = True, rounds: int = 20, seed: int = 0,
           tests: int = 20, target: str = "shape") -> None:
    """DAgger with the NMPC as the expert, resumable: round k pre-trains from scratch on the first
    ``episodes`` demonstrations plus every kept takeover episode of rounds < k, tests on ``tests``
    starts, then runs ``takeover`` NMPC episodes from where 1..``policy_steps`` of its greedy actions
    left the cloth. Each round's agent (OUT/round-k/agent.pt), result (result.json), kept episodes
    (takeover.mcap) and finished episode indices (ep-i.json) are written as they finish; a stopped
    run goes on where it stopped (a round whose agent.pt is gone is pre-trained again).
    ``--target``: the NMPC's flattening target (the datasets under docs/results/flatten-limits were
    collected with ``shape``). Prints one JSON line per round and a
    summary."""
    from dataclasses import replace

    import torch

    from common.mcaplog.dataset import append_episode
    from common.nmpc.demo import DemoConfig, Demonstrator, run_demo_episode
    from common.nmpc.problem import as_flatten_target

    torch.set_num_threads(1)
    out.mkdir(parents=True, exist_ok=True)
    config = {"demos": demos, "episodes": episodes, "takeover": takeover, "policy_steps": policy_steps,
              "depth": depth, "width": width, "lambda_bc": lambda_bc, "relative": relative, "rounds": rounds,
              "seed": seed, "tests": tests, "target": target}
    cfg_file = out / "config.json"
    if cfg_file.exists() and json.loads(cfg_file.read_text()) != config:
        raise SystemExit(f"{out} holds a run with other options ({cfg_file}); choose another --out")
    cfg_file.write_text(json.dumps(config))
    base = list(load_demos(demos).items())[:episodes]
    summary = []
    for it in range(iterations + 1):
        rdir = out / f"round-{it}"
        rdir.mkdir(exist_ok=True)
        more = [str(p) for k in range(it) if (p := out / f"round-{k}" / "takeover.mcap").exists()]
        data = _episodes(OrderedDict(base + list(load_demos(more).items())))
        if (rdir / "result.json").exists() and (rdir / "agent.pt").exists():
            agent = _build_agent(depth, width, lambda_bc, relative, seed)
            agent.load_state_dict(torch.load(rdir / "agent.pt", weights_only=False))
            result = json.loads((rdir / "result.json").read_text())
        else:
            start = time.perf_counter()
            agent, rewards = _pretrain(data, depth, width, lambda_bc, relative, rounds, seed, tests)
            torch.save(agent.state_dict(), rdir / "agent.tmp")
            os.replace(rdir / "agent.tmp", rdir / "agent.pt")
            result = {"round": it, "demos": len(data), "test_rewards": rewards,
                      "pretrain_s": round(time.perf_counter() - start)}
            (rdir / "result.json").write_text(json.dumps(result))
        print(json.dumps(result), flush=True)
        summary.append(result)
        if it == iterations:
            break

        def policy(state: np.ndarray, agent=agent) -> dict:
            return agent.act(state, explore=False)

        tenv = TakeoverEnv("flatten", "simple", max_actions=15, policy=policy,
                           steps=lambda s: 1 + s % policy_steps)
        base_cfg = DemoConfig.for_task("flatten")
        demo = Demonstrator(tenv, replace(base_cfg, nmpc=replace(base_cfg.nmpc, flatten_target=as_flatten_target(target))))
        first = 900_000 + 10_000 * seed + 1000 * it
        for i in range(takeover):
            marker = rdir / f"ep-{i:04d}.json"
            if marker.exists():
                continue
            name = f"nmpc-{first}-{i}"
            r = run_demo_episode(tenv, demo, name, seed=first + i)
            if r.kept and r.summary is not None:
                append_episode(rdir / "takeover.mcap", r.transitions, r.summary, run="dagger",
                               worker=f"nmpc-{first}", metadata={"task": "flatten"})
            marker.write_text(json.dumps({"kept": r.kept, "final_reward": r.final_reward,
                                          "steps": len(r.transitions), "failure": r.failure}))
        tenv.close()
    print(json.dumps({"dagger": config, "rounds": summary}))


def _columns(trs: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(δ, p_p, state, p_g) of transitions, as rows."""
    return (np.stack([t.delta for t in trs]), np.stack([t.p_p for t in trs]), np.stack([t.state for t in trs]),
            np.array([t.p_g for t in trs]))


@app.command("dagger-fit")
def dagger_fit(out: Path) -> None:
    """How well each round's agent of a ``dagger`` run reproduces the NMPC: on the demonstrations it
    was trained on, and on its own round's takeover episodes (states it never saw). For each: how often
    H picks the NMPC's endpoint, and how far μ(s, the NMPC's p_g) places from the NMPC's p_p (median,
    cm), beside a constant placement (the training demonstrations' mean move in the grasp frame)."""
    import torch

    torch.set_num_threads(1)
    cfg = json.loads((out / "config.json").read_text())
    if not cfg["relative"]:
        raise SystemExit("dagger-fit reads runs with --relative placements")
    base = list(load_demos(cfg["demos"]).items())[: cfg["episodes"]]
    rows = []
    for it in range(100):
        rdir = out / f"round-{it}"
        if not ((rdir / "agent.pt").exists() and (rdir / "takeover.mcap").exists()):
            break
        agent = _build_agent(cfg["depth"], cfg["width"], cfg["lambda_bc"], True, cfg["seed"])
        agent.load_state_dict(torch.load(rdir / "agent.pt", weights_only=False))
        more = [str(out / f"round-{k}" / "takeover.mcap") for k in range(it)]
        trained = [t for _, trs in base + list(load_demos(more).items()) for t in trs]
        held = [t for trs in load_demos([str(rdir / "takeover.mcap")]).values() for t in trs]
        # the constant placement: the training demonstrations' mean move in the grasp frame (in b's
        # units, an affine map of the move), with each state's own grasp point and the NMPC's δ
        mean_b = agent.scale.to_unit(*_columns(trained))[:, 3:].mean(axis=0)

        def fit(trs: list, agent=agent, mean_b=mean_b) -> dict:
            delta_demo, p_p_demo, s, p_g = _columns(trs)
            with torch.no_grad():
                b = agent.policy(agent.norm(s), torch.as_tensor(p_g)).numpy()
            _, mu = agent.scale.from_unit(b, s, p_g)
            b_const = agent.scale.to_unit(delta_demo, p_p_demo, s, p_g)
            b_const[:, 3:] = mean_b
            _, const = agent.scale.from_unit(b_const, s, p_g)
            cm = lambda ps: round(float(np.median([100 * np.linalg.norm(p[:2] - t.p_p[:2])  # noqa: E731
                                                   for p, t in zip(ps, trs)])), 1)
            return {"states": len(trs), "p_g_match": round(float((agent.select_grasp(s) == p_g).mean()), 3),
                    "p_p_cm": cm(mu), "constant_p_p_cm": cm(const)}

        rows.append({"round": it, "demos": len({t.episode for t in trained}),
                     "trained_on": fit(trained), "held_out": fit(held)})
        print(json.dumps(rows[-1]), flush=True)
    print(json.dumps({"dagger_fit": str(out), "rounds": rows}))


if __name__ == "__main__":
    app()
