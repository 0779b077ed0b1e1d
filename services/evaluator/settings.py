"""Settings of `hgcr evaluator`: CLI flags over HGCR_* environment variables over a --config file."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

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
    split: Literal["heldout", "validation"] = Field(
        "heldout", description="Which starts (common/tasks/starts.py): heldout (seeds 3000000 + j), the live answer "
        "to \"do the actors help?\", or validation (2000000 + j), the starts a run may choose its policy by (--keep).")
    episodes: int = Field(HELDOUT_EPISODES, ge=1, description="Starts per evaluation (seeds from --split's first).")
    every: float = Field(300.0, gt=0, description="Seconds from the start of one evaluation of the newest weights "
                         "to the next (the end of pre-training's is evaluated as soon as the learner has it).")
    poll: float = Field(2.0, gt=0, description="Seconds between asks for the end of pre-training's weights.")
    keep: Path | None = Field(None, description="With --split validation: write the weights that scored the highest "
                              "mean so far here (the end of pre-training's included; a tie keeps the earlier), "
                              "as `hgcr eval` reads them, so a run ends with the policy it validated best beside "
                              "its last one. A restarted validator keeps what is there unless it scores better.")

    @model_validator(mode="after")
    def _keep_on_validation(self) -> EvaluatorSettings:
        if self.keep is not None and self.split != "validation":
            raise ValueError("--keep chooses a policy by its evaluations, which only the validation starts may do "
                             "(--split validation): the held-out starts judge the chosen policy afterwards, and "
                             "a policy chosen by them would be judged by a best of its own tests")
        return self
