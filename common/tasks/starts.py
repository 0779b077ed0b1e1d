"""Which start states train, which test, which choose settings and which are held out.

Every start of a cloth env is drawn from its seed alone (``ClothEnv.reset(seed=...)``), and what a
seed draws depends on the task and mode, so one seed range per purpose serves every task and mode.
The ranges never meet, so a figure measured on the held-out starts comes from starts that no test
saw and no choice of a setting used:

| starts | seeds | used by |
|---|---|---|
| training rounds | seed · 100,003 + round (training seeds < 10) | `hgcr train`'s interaction rounds |
| test | 1,000,000 + j | `hgcr train`'s tests (the same starts every test) |
| validation | 2,000,000 + j | `hgcr eval` by default: to compare settings and checkpoints |
| held out | 3,000,000 + j | the final evaluation of `hgcr train`, `hgcr up` and grid cells, never to choose |
| workers | ≥ 2^24 | actors' and demo workers' episodes (`common.workers.episode_seed`) |
"""

from __future__ import annotations

TEST_SEED = 1_000_000
VALIDATION_SEED = 2_000_000
HELDOUT_SEED = 3_000_000
SPLIT_WIDTH = 1_000_000
"""Starts per range: j < 1,000,000."""
HELDOUT_EPISODES = 50
"""How many held-out starts a final evaluation uses by default."""
WORKER_SEEDS_FROM = 1 << 24
"""Workers' episode seeds lie at or above this, above every fixed range."""

ROUND_SEED_STRIDE = 100_003
"""Training round e of training seed s starts from seed s · ROUND_SEED_STRIDE + e."""

SPLITS = {"test": TEST_SEED, "validation": VALIDATION_SEED, "heldout": HELDOUT_SEED}


def split_of(seed: int) -> str | None:
    """The fixed range a start's seed belongs to, or None."""
    for name, first in SPLITS.items():
        if first <= seed < first + SPLIT_WIDTH:
            return name
    return None


def check_training_seeds(seed: int, rounds: int) -> None:
    """ValueError if the training rounds of ``seed`` (seed · 100,003 + 1 … + rounds) would start from a
    test, validation or held-out start: the held-out figure would then not be held out."""
    first, last = seed * ROUND_SEED_STRIDE + 1, seed * ROUND_SEED_STRIDE + rounds
    for name, lo in SPLITS.items():
        if first < lo + SPLIT_WIDTH and lo <= last:
            raise ValueError(f"--seed {seed}: its training rounds (starts {first}…{last}) overlap the {name} "
                             f"starts ({lo}…{lo + SPLIT_WIDTH - 1}); use a seed below 10")
