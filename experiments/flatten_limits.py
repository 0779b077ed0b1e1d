"""Diagnostics behind docs/training.md, "What limits flattening": each prints one JSON line.

    python experiments/flatten_limits.py stability --sigma 0.002 --seeds 6,123,142,188,95,12,42,116
    python experiments/flatten_limits.py rule --episodes 48 --seed 0
    python experiments/flatten_limits.py rule --episodes 10 --seed 1000000 --identities --over 0.05
    python experiments/flatten_limits.py mesh-state --demos docs/results/paper-scaled/demos/flatten-nmpc.mcap
    python experiments/flatten_limits.py teacher --target shape --mode challenging

- stability: is the NMPC's grasp a stable function of the cloth? The same start states solved again
  with the model's particles moved by Gaussian noise of ``sigma`` (m) in x and y.
- rule: flattening by a rule on the 28-d state alone (pull the octagon point most inside the flat
  square's support outward, 0.3 (1 − f_t) beyond it); ``--identities`` adds what the state does not
  carry, which cloth node each octagon point is: fit the flat square to the eight and pull the worst
  placed one to its fitted place.
- teacher: the NMPC demonstrator itself as the policy on the reference trainer's 10 test starts, the
  score a learner that imitated it perfectly would get.
- mesh-state: HGCR-DDPG (2 × 64, λ_bc 10,000, seed 0, 20 pre-training rounds and one epoch) from an
  NMPC dataset replayed with the whole mesh appended to the state (every node's x, y from the contour
  centre): the bound on what a better state could give with these demonstrations and this learner.
"""

from __future__ import annotations

import json
import time
from collections import OrderedDict

import numpy as np
import typer

from common.sim import cloth, geometry
from common.sim.env import ClothEnv
from common.sim.oracle import _fit_rigid
from common.tasks import CLOTH_SIDE_M

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
THETA = np.arange(8) * np.pi / 4
FLAT_SUPPORT = 0.5 * CLOTH_SIDE_M * (np.abs(np.cos(THETA)) + np.abs(np.sin(THETA)))
"""h(θ) of the flat square at the start pose in the octagon's eight directions."""


def rule_action(env: ClothEnv, state: np.ndarray, identities: bool, over: float | None) -> dict:
    ends, centre = state[:24].reshape(8, 3).astype(np.float64), state[24:27].astype(np.float64)
    lo, hi = env.workspace
    if identities:
        nodes = env.world.nodes()
        idx = geometry.octagon(nodes[:, :2])  # the state's endpoints as cloth nodes
        flat = cloth.grid_vertices(env.world.config.n, env.world.config.side)[idx, :2]
        first = np.unique(idx, return_index=True)[1]
        fitted = np.full((8, 2), np.nan)
        fitted[first] = _fit_rigid(flat[first], ends[first, :2])
        err = np.nan_to_num(np.linalg.norm(fitted - ends[:, :2], axis=1), nan=-1.0)
        i = int(np.argmax(err))
        away = fitted[i] - ends[i, :2]
        goal = fitted[i] + (0.05 if over is None else over) * away / max(np.linalg.norm(away), 1e-9)
    else:
        support = np.einsum("ij,ij->i", ends[:, :2] - centre[:2], geometry.OCTAGON_DIRECTIONS)
        deficit = FLAT_SUPPORT - support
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
def teacher(target: str = "square", mode: str = "simple", episodes: int = 10, seed: int = 1_000_000) -> None:
    """The NMPC demonstrator as the policy on the reference trainer's test starts (seeds seed + j,
    t_m of the mode, no stopping rule; once it has nothing worth a grasp it holds): what a learner
    imitating it could reach."""
    from dataclasses import replace

    from common.nmpc.demo import DemoConfig, Demonstrator
    from common.sim.rollout import run_episode

    base = DemoConfig.for_task("flatten")
    env = ClothEnv("flatten", mode)
    demo = Demonstrator(env, replace(base, nmpc=replace(base.nmpc, flatten_target=target)))

    def policy(e: ClothEnv, state: np.ndarray, t: int) -> dict:
        if t == 0:
            demo.reset()
        action = demo(e, state, t)
        return demo.hold_action(e, state) if action is None else action

    runs = [run_episode(env, policy, f"teacher-{seed + j}", seed=seed + j) for j in range(episodes)]
    env.close()
    totals, finals = [r.summary.ret for r in runs], [r.transitions[-1].reward for r in runs]
    print(json.dumps({"target": target, "mode": mode, "episodes": episodes, "seed": seed,
                      "total": round(float(np.mean(totals)), 1), "final": round(float(np.mean(finals)), 1)}))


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
            demo.particles = (lambda: read() + rng.normal(0, sigma, read().shape) * [1, 1, 0]) if noisy else read
            demo.reset()
            demo(env, state, 0)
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


@app.command("mesh-state")
def mesh_state(demos: str = "docs/results/paper-scaled/demos/flatten-nmpc.mcap", episodes: int = 100,
               epochs: int = 1) -> None:
    """Train HGCR-DDPG from NMPC demonstrations replayed with the whole mesh in the state."""
    import torch

    from common.algo.hgcr import HGCRDDPG
    from common.algo.loop import Schedule, train
    from common.mcaplog.dataset import read_transitions
    from common.tasks import task_spec
    from services.commands.train import hyperparameters

    by_episode: OrderedDict[str, list] = OrderedDict()
    for _, tr in read_transitions(demos):
        by_episode.setdefault(tr.episode, []).append(tr)
    env = MeshStateEnv("flatten", "simple", max_actions=15)
    replayed = []
    for name, trs in list(by_episode.items())[:episodes]:  # NMPC episode "nmpc-<seed>-<i>" starts at seed + i
        seed = sum(int(x) for x in name.split("-")[1:])
        state, _ = env.reset(seed=seed)
        steps = []
        for tr in sorted(trs, key=lambda t: t.step):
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
                     hyperparameters(None, ["lambda_bc=10000"], 2, 64), seed=0)
    schedule = Schedule(pretrain_rounds=20, epochs=epochs, rounds_per_epoch=20, updates_per_step=spec.t_n,
                        test_episodes=10, pretrain_test_every=10)
    start = time.perf_counter()
    log = train(agent, MeshStateEnv("flatten", "simple"), MeshStateEnv("flatten", "simple"), replayed, schedule, seed=0)
    print(json.dumps({"state_dim": len(replayed[0][0]["state"]), "episodes": len(replayed),
                      "test_rounds": [t.round for t in log.tests], "test_rewards": [round(t.mean, 1) for t in log.tests],
                      "wall_s": round(time.perf_counter() - start)}))


if __name__ == "__main__":
    app()
