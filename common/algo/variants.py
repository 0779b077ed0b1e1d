"""The eight algorithms of the paper's ablation, by number and by name.

The paper codes HGCR-DDPG as 1 and Rainbow-DDPG as 8 (its global table); the supplementary table that
gives the codes of the other six is not in the text, so 2–7 follow the order of the paper's list of
comparative algorithms (Section IV.A, items 2–7).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from pydantic import AfterValidator

GRASP_RULES = ("htsk", "random", "uniform", "neural")


@dataclass(frozen=True)
class Variant:
    code: int
    name: str
    gabc: bool
    """Q_diff in the critic loss during pre-training (λ_diff = 1, then 0)."""
    cpl: bool
    """Conditional policy learning: p_g chosen first, μ(s, p_g) conditioned on it."""
    grasp: str
    """How p_g is chosen: HTSK on D_grasp, a random D_grasp label, uniform over the k endpoints, or a
    neural head trained with cross-entropy alongside the actor (no CPL)."""


ALGORITHMS: dict[int, Variant] = {v.code: v for v in (
    Variant(1, "hgcr-ddpg", gabc=True, cpl=True, grasp="htsk"),
    Variant(2, "rainbow-ddpg+gabc", gabc=True, cpl=False, grasp="neural"),
    Variant(3, "rainbow-ddpg+cpl+htsk", gabc=False, cpl=True, grasp="htsk"),
    Variant(4, "rainbow-ddpg+cpl+random", gabc=False, cpl=True, grasp="random"),
    Variant(5, "rainbow-ddpg+cpl+uniform", gabc=False, cpl=True, grasp="uniform"),
    Variant(6, "rainbow-ddpg+gabc+cpl+random", gabc=True, cpl=True, grasp="random"),
    Variant(7, "rainbow-ddpg+gabc+cpl+uniform", gabc=True, cpl=True, grasp="uniform"),
    Variant(8, "rainbow-ddpg", gabc=False, cpl=False, grasp="neural"),
)}


def variant(which: int | str) -> Variant:
    """An algorithm by its code (1–8, also as a string) or its name (case-insensitive)."""
    if isinstance(which, str) and which.strip().isdigit():
        which = int(which)
    if isinstance(which, int):
        if which in ALGORITHMS:
            return ALGORITHMS[which]
    else:
        for v in ALGORITHMS.values():
            if v.name == which.strip().lower():
                return v
    names = ", ".join(f"{v.code}={v.name}" for v in ALGORITHMS.values())
    raise ValueError(f"unknown algorithm {which!r}; expected one of {names}")


AlgoCode = Annotated[str, AfterValidator(lambda value: str(variant(value).code))]
"""An algorithm setting: its code 1–8 or its name, kept as the code; a ValueError names the algorithms."""
