"""Figures shared by the commands: the learner's loss, Q and BC-activity panels under a reward curve."""

from __future__ import annotations

from collections.abc import Sequence

LOSSES = (("loss_critic", "tab:blue"), ("loss_actor", "tab:orange"), ("loss_bc", "tab:green"),
          ("q_diff", "tab:purple"))


def learning_panels(lax, qax, x: Sequence[float], rows: Sequence[dict[str, float]], xlabel: str) -> None:
    """Mean losses (symlog) on ``lax``; mean Q_1(s, a) and the BC share on ``qax`` (``rows``: the
    `UpdateStats.means` of each point of ``x``)."""
    nan = float("nan")
    for name, color in LOSSES:
        lax.plot(x, [r.get(name, nan) for r in rows], "o-", ms=3, color=color, label=name)
    lax.set_ylabel("mean loss")
    lax.set_yscale("symlog", linthresh=1e-2)
    lax.grid(alpha=0.3)
    lax.legend(loc="upper right", fontsize=7, ncol=2)
    qax.plot(x, [r.get("q_mean", nan) for r in rows], "o-", ms=3, color="tab:red", label="mean Q_1(s, a)")
    qax.set_ylabel("Q (reward units)")
    qax.set_xlabel(xlabel)
    qax.grid(alpha=0.3)
    bax = qax.twinx()
    bax.plot(x, [r.get("bc_active", nan) for r in rows], "s--", ms=3, color="tab:gray",
             label="BC active (share of demos)")
    bax.plot(x, [r.get("demo_share", nan) for r in rows], "^:", ms=3, color="tab:brown",
             label="D_demo share of batches")
    bax.set_ylim(0, 1.05)
    bax.set_ylabel("share")
    qax.legend(loc="upper left", fontsize=7)
    bax.legend(loc="lower right", fontsize=7)
