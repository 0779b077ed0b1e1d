"""Settings of `hgcr evaluator`: CLI flags over HGCR_* environment variables over a --config file."""

from __future__ import annotations

from pydantic import Field

from common.settings import Settings
from common.sim.engine import DEFAULT_ENGINE, Engine
from common.tasks import Mode, TaskName
from common.tasks.starts import HELDOUT_EPISODES


class EvaluatorSettings(Settings):

    run: str = "default"
    task: TaskName = "diagonal-fold"
    mode: Mode = "simple"
    engine: Engine = Field(DEFAULT_ENGINE, description="The cloth's physics (the learner's).")
    worker: str = Field("evaluator-0", description="Id of this evaluator on the bus.")
    episodes: int = Field(HELDOUT_EPISODES, ge=1, description="Held-out starts per evaluation (seeds 3000000 + j).")
    every: float = Field(300.0, gt=0, description="Seconds from the start of one evaluation of the newest weights "
                         "to the next (the end of pre-training's is evaluated as soon as the learner has it).")
    poll: float = Field(2.0, gt=0, description="Seconds between asks for the end of pre-training's weights.")
