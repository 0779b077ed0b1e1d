"""The algorithm's hyperparameters as settings: the one model `hgcr train` and the learner both read.

`AlgoSettings` is `HGCRConfig` (every field, the ``htsk`` table included) read from flags,
``HGCR_*`` variables (``HGCR_LAMBDA_BC=5``, ``HGCR_HTSK__RULES=12``) and a ``--config`` file.
"""

from __future__ import annotations

from common.algo.hgcr import HGCRConfig
from common.settings import Settings
from common.tasks import task_spec


class AlgoSettings(Settings, HGCRConfig):
    model_config = Settings.model_config

    def hgcr_config(self, task: str | None = None) -> HGCRConfig:
        """The plain hyperparameter model the algorithm takes, for ``task``: its own λ_bc
        (`TaskSpec.lambda_bc`) where it has one and these settings do not set λ_bc (flag, variable or
        file)."""
        values = self.model_dump(include=set(HGCRConfig.model_fields))
        own = task_spec(task).lambda_bc if task is not None else None
        if own is not None and "lambda_bc" not in self.model_fields_set:
            values["lambda_bc"] = own
        return HGCRConfig.model_validate(values)
