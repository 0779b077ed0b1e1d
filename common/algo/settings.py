"""The algorithm's hyperparameters as settings: the one model `hgcr train` and the learner both read.

`AlgoSettings` is `HGCRConfig` (every field, the ``htsk`` table included) read from flags,
``HGCR_*`` variables (``HGCR_LAMBDA_BC=5``, ``HGCR_HTSK__RULES=12``) and a ``--config`` file.
"""

from __future__ import annotations

from common.algo.hgcr import HGCRConfig
from common.settings import Settings


class AlgoSettings(Settings, HGCRConfig):
    model_config = Settings.model_config

    def hgcr_config(self) -> HGCRConfig:
        """The plain hyperparameter model the algorithm takes."""
        return HGCRConfig.model_validate(self.model_dump(include=set(HGCRConfig.model_fields)))
