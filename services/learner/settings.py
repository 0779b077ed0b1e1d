"""Settings of `hgcr learner`: CLI flags over HGCR_* environment variables over a --config file."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field

from common.algo.settings import AlgoSettings
from common.sim.engine import DEFAULT_ENGINE, Engine
from common.tasks import Mode, TaskName


class LearnerSettings(AlgoSettings):
    """The learner's own settings, and (inherited) every hyperparameter of the algorithm
    (`--lambda-bc`, `--htsk.rules`, … / ``HGCR_LAMBDA_BC``, ``HGCR_HTSK__RULES``, …)."""

    run: str = "default"
    task: TaskName = "diagonal-fold"
    mode: Mode = "simple"
    algo: str = Field("1", description="Algorithm 1–8 or its name.")
    seed: int = 0
    worker: str = Field("learner-0", description="Id of this learner on the bus.")
    engine: Engine = Field(
        DEFAULT_ENGINE, description="The cloth's physics this learner trains on: transitions of an actor or "
        "demonstration worker that announces another engine, and datasets recorded on one, are refused.")
    preload: list[Path] = Field([], description="MCAP logs or datasets whose transitions fill the buffers first.")
    min_demos: int = Field(20, description="Demonstration transitions needed before H is fitted and weights go out.")
    min_size: int = Field(20, description="Replay items needed before learning.")
    updates_per_insert: float = Field(0.0, description="Updates per agent transition received "
                                      "(rate limiter; 0: the paper's t_n for the task).")
    pretrain_updates: int = Field(-1, description="GABC pre-training updates on D_demo only "
                                  "(-1: M_p = 20 rounds × t_m × t_n).")
    publish_every: int = Field(20, description="Publish weights every N updates.")
    checkpoint_dir: Path | None = Field(None, description="Where checkpoints go (none: no checkpoints).")
    checkpoint_every: float = Field(60.0, description="Seconds between checkpoints.")
    catch_up: list[Path] = Field([], description="Recorder log folders or files: on start, transitions the "
                                 "learner has not seen (sent while it was down) are read from them.")
    catch_up_wait: float = Field(3.0, description="Seconds to wait after subscribing before reading the logs "
                                 "(longer than the recorder's flush interval).")
    ack_every: float = Field(0.2, description="Seconds between acknowledgements to the senders (their credit).")
    await_workers: list[str] = Field([], description="Worker kinds (e.g. recorder) that must be alive before "
                                     "this learner declares itself alive; workers send only once a learner is, "
                                     "so nothing they send is missed by the log.")
    max_updates: int = Field(0, description="Stop after this many updates (0: until stopped).")
    silence_warn: float = Field(30.0, description="Warn when a live worker sent nothing for this many seconds.")
