"""Settings of `hgcr nmpc-demo`: CLI flags over HGCR_* environment variables over a --config file."""

from __future__ import annotations

from dataclasses import replace
from typing import Literal

from pydantic import Field

from common.nmpc.demo import DemoConfig
from common.nmpc.problem import FlattenTarget, NMPCConfig
from common.settings import Settings
from common.sim.engine import DEFAULT_ENGINE, Engine
from common.tasks import TaskName
from common.workers import WorkerSettings


class NMPCEpisodeSettings(Settings):
    """How an NMPC demonstration episode is made: the settings `hgcr nmpc-demo` and `hgcr nmpc
    collect` share (unset: the task's `DemoConfig`, docs/nmpc.md)."""

    task: TaskName = "diagonal-fold"
    horizon: int = Field(NMPCConfig.horizon, ge=1, description="H_p, the NMPC's prediction horizon (model steps).")
    max_steps: int = Field(DemoConfig.max_steps, ge=1, description="Cap on actions per episode.")
    flatten_target: FlattenTarget = Field(
        NMPCConfig.flatten_target, description="Flattening cost: every particle at its place on a flat square of the solve's "
        "choosing, every particle pair at its flat distance, or the paper's two diagonals.")
    held: Literal["unmoved", "still-half"] | None = Field(
        None, description="Particles the force penalty holds: every one still where the episode found it, or those "
        "of them on the half a fold leaves in place (default: the task's).")
    grasp: Literal["force", "deficit"] = Field(
        "force", description="Which endpoint is grasped: the one whose particles carry the largest optimal force "
        "(the paper's mapping), or for flattening the octagon point furthest inside the flat square's reach.")
    delta_rule: Literal["forces", "zero"] = Field(
        "forces", description="Where the gripper closes: forces (the paper's mapping: on the particle with the "
        "largest force near p_g) or zero (on the endpoint itself, δ = 0; docs/nmpc.md, \"δ rule\").")
    deficit_choices: int = Field(1, ge=1, le=8, description="With grasp deficit and delta_rule zero: the forces "
                                 "choose p_g among this many octagon points of largest deficit (1: the deficit's own).")
    placement: Literal["forces", "outward"] = Field(
        "forces", description="Where the grasped particle goes: forces (the paper's x*_{t+1}) or outward "
        "(flattening: along the grasped octagon point's outward direction, as far as the forces carry it).")
    overshoot: float | None = Field(None, ge=0.0, le=0.3, description="How far (m) p_p is carried beyond the "
                                    "predicted place, along the move (default: the task's).")
    stop: bool = Field(True, description="End an episode by the NMPC's stopping rule (settled, nothing worth "
                       "a grasp, or --max-steps); false: act until the env ends it (done or t_m actions).")
    engine: Engine = Field(
        DEFAULT_ENGINE, description="The cloth's physics; mujoco: a cloth whose layers collide, for flattening "
        "(docs/sim.md). The actors must simulate the same one.")
    r_ts: float | None = Field(None, description="Keep threshold on the final reward (default: the task's).")

    def demo_config(self) -> DemoConfig:
        """The task's `DemoConfig` with these settings in it: what the `Demonstrator` runs."""
        base = DemoConfig.for_task(self.task)
        return replace(base, nmpc=replace(base.nmpc, horizon=self.horizon, flatten_target=self.flatten_target),
                       max_steps=self.max_steps, r_ts=self.r_ts, held=self.held or base.held, grasp=self.grasp,
                       delta_rule=self.delta_rule, stop=self.stop, deficit_choices=self.deficit_choices,
                       placement=self.placement, overshoot=base.overshoot if self.overshoot is None else self.overshoot)


class NMPCDemoSettings(NMPCEpisodeSettings, WorkerSettings):
    """`hgcr nmpc-demo`: a worker streaming NMPC demonstrations to the learner."""

    episodes: int = Field(0, description="Stop after this many kept episodes (0: until stopped); with --teach, "
                          "this many from the starts first (0: none).")
    teach: bool = Field(False, description="Teacher rounds (not in the paper; docs/training.md, \"Teacher rounds\"): "
                        "after --episodes, take episodes over from the learner's newest policy until stopped: the "
                        "policy acts 1 … t_m − 1 actions (greedy), the NMPC finishes, and the NMPC's steps of a kept "
                        "episode are sent as demonstrations.")
    weights_timeout: float = Field(120.0, gt=0, description="With --teach: seconds to wait for the first weights.")
