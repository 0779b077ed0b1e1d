"""The algorithm's hyperparameters as settings: the one model `hgcr train` and the learner both read.

`AlgoSettings` is `HGCRConfig` (every field, the ``htsk`` table included) read from flags,
``HGCR_*`` variables (``HGCR_LAMBDA_BC=5``, ``HGCR_HTSK__RULES=12``) and a ``--config`` file.
"""

from __future__ import annotations

from typing import Any

from common.algo.hgcr import HGCRConfig
from common.algo.htsk import HTSKConfig
from common.settings import Settings


class AlgoSettings(Settings, HGCRConfig):
    model_config = Settings.model_config

    def hgcr_config(self) -> HGCRConfig:
        """The plain hyperparameter model the algorithm takes."""
        return HGCRConfig.model_validate(self.model_dump(include=set(HGCRConfig.model_fields)))


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``NAME=VALUE`` strings (``htsk.NAME=VALUE`` for the grasp selector) as a nested mapping; the
    values stay strings for the model to validate. ValueError for a name the model does not have."""
    out: dict[str, Any] = {}
    top = set(HGCRConfig.model_fields) - {"htsk"}
    htsk = set(HTSKConfig.model_fields)
    for item in items:
        name, sep, value = item.partition("=")
        head, _, sub = name.partition(".")
        if not sep or not (name in top or (head == "htsk" and sub in htsk)):
            raise ValueError(f"--set {item!r}: expected NAME=VALUE with NAME one of {sorted(top)} "
                             f"or htsk.<{'|'.join(sorted(htsk))}>")
        if sub:
            out.setdefault("htsk", {})[sub] = value
        else:
            out[name] = value
    return out
