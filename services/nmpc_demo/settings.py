"""Settings of `hgcr nmpc-demo`: CLI flags over HGCR_* environment variables over a --config file."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from common.nmpc.demo import DemoConfig
from common.nmpc.problem import FlattenTarget, NMPCConfig
from common.settings import Settings
from common.sim.engine import DEFAULT_ENGINE, Engine
from common.workers import default_incarnation, default_worker


class NMPCDemoSettings(Settings):

    run: str = "default"
    task: str = "diagonal-fold"
    worker: str = Field(default_factory=lambda: default_worker(),
                        description="Worker id: the last part of this worker's keys (default: host name and pid).")
    seed: int = Field(0, description="Root seed; episode seeds derive from it and the worker id.")
    incarnation: int = Field(default_factory=lambda data: default_incarnation(data["worker"]), ge=0,
                             description="Restarts of this worker so far: `hgcr up` sets it when it restarts one; "
                             "for the default worker id, the starts of that id counted in the temporary folder "
                             "(a container restarted in place keeps both); else 0. Episode ids and seeds then derive from "
                             "<worker>.r<N>, so a restarted worker does not replay the episodes it played before.")
    episodes: int = Field(0, description="Stop after this many kept episodes (0: until stopped).")
    horizon: int = Field(NMPCConfig.horizon, ge=1, description="H_p, the NMPC's prediction horizon (model steps).")
    max_steps: int = Field(DemoConfig.max_steps, ge=1, description="Cap on actions per episode.")
    flatten_target: FlattenTarget = Field(
        NMPCConfig.flatten_target, description="Flattening cost: every particle at its place on a flat square of the solve's "
        "choosing, every particle pair at its flat distance, or the paper's two diagonals.")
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
    window: int = Field(1000, description="Transitions that may be ahead of the learner's last ack.")
    batch: int = Field(64, ge=1, le=4096, description="Most transitions in one message: a batch goes out at an "
                       "episode's end, when full, or --batch-delay s after its first transition (1: one per message).")
    batch_delay: float = Field(0.05, gt=0, description="Longest a transition waits in an open batch (s).")
    await_workers: list[str] = Field(["learner"], description="Worker kinds that must be alive before the "
                                     "first transition goes out (nothing is sent into an empty bus).")
