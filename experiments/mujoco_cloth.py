"""Flattening on a cloth whose layers collide: MuJoCo's flex cloth behind the ClothWorld interface.

docs/training.md ("What limits flattening") traces flattening's failure to PyBullet's cloth, whose
crumpled layers pass through each other, so that a δ off by a centimetre grasps a node of another part
of the cloth. PyBullet's own self-collision explodes (docs/sim.md). This probe asks whether another
engine's cloth, with real layers, makes the deficit NMPC's score less sensitive to δ. Each command
prints one JSON line (one core: ``taskset -c 0``, ``OMP_NUM_THREADS=1``)::

    python experiments/mujoco_cloth.py crumple --seeds 0,1,2,3,4,5,6,7
    python experiments/mujoco_cloth.py crumple --seeds 0,1,2,3 --no-self-collision
    python experiments/mujoco_cloth.py teacher --jitter 0.0 --friction 0.6
    python experiments/mujoco_cloth.py teacher --jitter 0.03 --friction 0.6
    python experiments/mujoco_cloth.py teacher --grasp any --friction 1.2
    python experiments/mujoco_cloth.py teacher --overshoot 0.16 --delta-rule zero --endpoint force
    python experiments/mujoco_cloth.py teacher --overshoot 0.16 --delta-rule zero --deficit-choices 3
    python experiments/mujoco_cloth.py teacher --overshoot 0.16 --delta-rule zero --placement outward
    python experiments/mujoco_cloth.py rule --jitter 0.01
    python experiments/mujoco_cloth.py rule --seed 0 --episodes 20 --out docs/results/flatten-limits/flatten-rule-mujoco-s0.mcap

- crumple: the task's start (the env's 10 random actions) on the MuJoCo cloth: f after it, seconds per
  action, the closest two vertices that are not mesh neighbours (layers resting on each other sit at
  twice the vertex radius; 0 means they pass through), and the first seed again (bit-identical?).
- teacher: the deficit-rule NMPC of ``flatten_limits.py parts`` on the reference trainer's 10 test
  starts, acting all t_m, δ moved by Gaussian noise of std ``--jitter`` (m). ``--grasp top`` (the
  demonstrator's own rule, `Demonstrator.graspable`) lets it choose only particles on top of the cloth
  where they lie, the ones a gripper descending there would close on; ``any`` lets it choose any
  particle, as on PyBullet's cloth. ``--endpoint force`` takes p_g by the forces instead of the
  deficit (`DemoConfig.grasp`); with ``--delta-rule zero`` that is the endpoint whose taken particle
  carries the largest force; ``--deficit-choices K`` (with the deficit endpoint and δ = 0) lets the
  forces choose among the K points of largest deficit; ``--placement outward`` carries the grasped
  particle along its octagon point's outward direction, as far as the forces carry it that way.
- rule: the 28-d rule of ``flatten_limits.py rule`` (δ = 0, then the same noise); ``--out`` keeps its
  good episodes as demonstrations, a source whose actions the state determines.

Needs the ``mujoco`` package (a dependency of the project). The cloth is the project's (9 × 9 nodes, 0.24 m,
0.1 kg, edges of fixed length, no bending stiffness); the primitive is `ClothWorld.grasp_place`'s
(grasp the highest node within 2.5 cm of g_t, carry on the task's arc at 0.2 m/s, release, settle).
There is no arm: reachability is not checked.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import typer

from common.sim.engine import SimConfig, engine_record
from common.sim.env import DELTA_MAX, ClothEnv
from common.sim.flex import FlexClothWorld, FlexConfig

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
TEST_SEED = 1_000_000
"""The reference trainer's test starts are seeds TEST_SEED + j."""


def flex_env(flex: FlexConfig, mode: str = "simple") -> ClothEnv:
    """A flattening ClothEnv whose world is the MuJoCo cloth; the paths step at MuJoCo's dt."""
    env = ClothEnv("flatten", mode)
    env.world.close()
    env.world = FlexClothWorld(SimConfig.for_task("flatten"), flex)
    return env


def _jittered(action: dict, noise: np.random.Generator, jitter: float, env: ClothEnv) -> dict:
    """δ moved by Gaussian noise (x, y) within its bound; the placement keeps its move from the grasp."""
    if jitter <= 0:
        return action
    d = np.clip(action["delta"] + np.r_[noise.normal(0.0, jitter, 2), 0.0], -DELTA_MAX, DELTA_MAX)
    lo, hi = env.workspace
    p_p = np.clip(action["p_p"] + np.r_[d[:2] - action["delta"][:2], 0.0], lo, hi)
    return dict(action, delta=d.astype(np.float32), p_p=np.r_[p_p[:2], 0.0].astype(np.float32))


def _report(runs: list, **fields) -> None:
    totals = [r.summary.ret for r in runs]
    print(json.dumps(fields | {"episodes": len(runs), "total": round(float(np.mean(totals)), 1),
                               "total_std": round(float(np.std(totals)), 1),
                               "f_t": round(float(np.mean([r.summary.f_t for r in runs])), 3),
                               "actions": round(float(np.mean([r.summary.steps for r in runs])), 2),
                               "per_episode": [round(float(t), 1) for t in totals]}))


@app.command()
def crumple(seeds: str = "0,1,2,3,4,5,6,7", self_collision: bool = True, friction: float = FlexConfig.friction) -> None:
    """The flattening start on the MuJoCo cloth, seed by seed, and the first seed again."""
    env = flex_env(FlexConfig(self_collision=self_collision, friction=friction))
    rows = []
    for seed in [int(s) for s in seeds.split(",")]:
        start = time.perf_counter()
        _, info = env.reset(seed=seed)
        assert isinstance(env.world, FlexClothWorld)
        rows.append({"seed": seed, "f": round(info["f_t"], 3),
                     "s_per_action": round((time.perf_counter() - start) / env.disturbances, 2),
                     "closest_mm": round(1000 * env.world.closest_non_neighbours(), 1)})
    first = env.world.nodes()
    env.reset(seed=rows[-1]["seed"])
    again = float(np.abs(env.world.nodes() - first).max())
    env.close()
    print(json.dumps({"self_collision": self_collision, "friction": friction, "rows": rows,
                      "f_mean": round(float(np.mean([r["f"] for r in rows])), 3),
                      "s_per_action_mean": round(float(np.mean([r["s_per_action"] for r in rows])), 2),
                      "repeat_max_diff_m": again}))


@app.command()
def teacher(jitter: float = 0.0, friction: float = FlexConfig.friction, grasp: str = "top", episodes: int = 10,
            seed: int = TEST_SEED, overshoot: float | None = None, delta_rule: str = "forces",
            endpoint: str = "deficit", deficit_choices: int = 1, placement: str = "forces") -> None:
    """The NMPC on the MuJoCo cloth (acting all t_m), δ moved by noise of std ``jitter``; ``overshoot``,
    ``delta_rule`` and ``endpoint`` (`DemoConfig.grasp`: deficit or force) replace the task's
    `DemoConfig` values."""
    from common.nmpc.demo import DemoConfig, Demonstrator
    from common.sim.rollout import run_episode

    if grasp not in ("top", "any"):
        raise typer.BadParameter("--grasp is top or any")
    env = flex_env(FlexConfig(friction=friction))
    base = DemoConfig.for_task("flatten")
    demo = Demonstrator(env, replace(base, grasp=endpoint, min_force=0.0, delta_rule=delta_rule,
                                     deficit_choices=deficit_choices, placement=placement,
                                     overshoot=base.overshoot if overshoot is None else overshoot))
    if grasp == "any":  # as if every particle could be grasped, which only PyBullet's cloth allows
        demo.graspable = lambda: None  # type: ignore[method-assign,assignment,return-value]  # None: every particle
    noise = np.random.default_rng(seed)

    def policy(e: ClothEnv, state: np.ndarray, t: int) -> dict:
        if t == 0:
            demo.reset()
        action = demo(e, state, t)
        if action is None:
            raise RuntimeError(f"the NMPC ended the episode at step {t}")
        return _jittered(action, noise, jitter, e)

    try:
        runs = [run_episode(env, policy, f"mujoco-teacher-{seed + j}", seed=seed + j) for j in range(episodes)]
    finally:
        env.close()
    _report(runs, teacher=f"{endpoint} NMPC", grasp=grasp, jitter=jitter, friction=friction, seed=seed,
            overshoot=demo.config.overshoot, delta_rule=delta_rule, deficit_choices=deficit_choices,
            placement=placement)


@app.command()
def rule(jitter: float = 0.0, friction: float = FlexConfig.friction, episodes: int = 10, seed: int = TEST_SEED,
         out: Path | None = None, keep: float = 60.0) -> None:
    """The 28-d rule of flatten_limits.py on the MuJoCo cloth, δ = 0 moved by noise of std ``jitter``;
    ``--out`` writes the episodes whose final reward reaches ``keep`` (the NMPC collector's r_ts) as a
    demonstration dataset of the mujoco engine."""
    import sys

    from common.mcaplog.dataset import DatasetWriter
    from common.sim.rollout import run_episode

    sys.path.insert(0, str(Path(__file__).parent))
    from flatten_limits import rule_action

    env = flex_env(FlexConfig(friction=friction))
    noise = np.random.default_rng(seed)
    runs = [run_episode(env, lambda e, s, t: _jittered(rule_action(e, s, False, None), noise, jitter, e),
                        f"mujoco-rule-{seed + j}", seed=seed + j) for j in range(episodes)]
    env.close()
    kept = [r for r in runs if r.transitions[-1].reward >= keep]
    if out is not None:
        writer = DatasetWriter(out, run="rule", source="demo", worker=f"rule-{seed}", metadata={
            "task": "flatten", "mode": "simple", "seed": str(seed), "episodes": str(episodes), "policy": "28-d rule",
            "jitter": str(jitter), "friction": str(friction), "engine": "mujoco"}
            | engine_record("mujoco", FlexConfig(friction=friction)))
        with writer:
            for r in kept:
                writer.add_episode(r.transitions, r.summary)
    _report(runs, teacher="28-d rule", jitter=jitter, friction=friction, seed=seed, kept=len(kept),
            kept_final=round(float(np.mean([r.transitions[-1].reward for r in kept])), 1) if kept else None,
            out=str(out) if out else None)


if __name__ == "__main__":
    app()
