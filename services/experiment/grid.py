"""A grid file: which cells an experiment runs, with which protocol, from which demonstrations.

A grid is a union of blocks; each block is a product algorithm × task × mode × demonstration
episodes × demonstration source × seed, so one file can hold "all eight algorithms on the diagonal
fold" beside "algorithms 1 and 8 on every task". The protocol (the schedule of Algorithm 1's
reference trainer) is the paper's unless the file scales it, and is the same for every cell, so that
the report compares like with like.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, field_validator

from common.algo.variants import variant
from common.sim.engine import DEFAULT_ENGINE, ENGINES
from common.tasks import MODES, TASKS

SOURCES = ("nmpc", "oracle", "person")
"""Demonstration sources: NMPC (Algorithm 2), the scripted oracle, and the person-like source."""


def task_label(task: str, engine: str) -> str:
    """A task as the report's tables name it: the task, and the engine where it is not the default
    (another physics is another experiment)."""
    return task if engine == DEFAULT_ENGINE else f"{task}@{engine}"


class Protocol(BaseModel):
    """The paper's protocol (Section IV.A) with every count scalable."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)

    pretrain_rounds: int = Field(20, ge=0)
    """M_p: pre-training rounds (GABC, D_demo only)."""
    pretrain_test_every: int = Field(5, ge=1)
    """A test after every this many pre-training rounds."""
    epochs: int = Field(30, ge=0)
    """Training epochs after pre-training; a test after each (the paper: 30, so 35 test epochs)."""
    rounds_per_epoch: int = Field(20, ge=1)
    test_episodes: int = Field(10, ge=1)
    updates_per_step: dict[str, int] = Field(default_factory=dict)
    """t_n by task; a task not named takes the paper's (80 / 40 / 20)."""
    set: dict[str, Any] = Field(default_factory=dict)
    """Hyperparameter overrides for every cell (`HGCRConfig`'s field names, ``htsk.NAME`` for the grasp selector's; `hgcr train` takes each as a flag)."""
    heldout_episodes: int = Field(50, ge=0)
    """Held-out starts each cell's end-of-pre-training and final policy act from at its end (the
    cell's headline; `common.tasks.starts`). Training does not depend on it, so the protocol key leaves
    it out."""

    @field_validator("updates_per_step")
    @classmethod
    def _known_tasks(cls, v: dict[str, int]) -> dict[str, int]:
        for task, n in v.items():
            if task not in TASKS:
                raise ValueError(f"updates_per_step names unknown task {task!r}; expected one of {sorted(TASKS)}")
            if n < 1:
                raise ValueError(f"updates_per_step[{task}] must be ≥ 1, got {n}")
        return v

    def t_n(self, task: str) -> int:
        return self.updates_per_step.get(task, TASKS[task].t_n)

    def test_epochs(self) -> int:
        """Tests per cell: the initial policy, one per pre-training block, one per epoch."""
        return 1 + self.pretrain_rounds // self.pretrain_test_every + self.epochs


class Block(BaseModel):
    """One product of cells."""

    model_config = ConfigDict(extra="forbid")

    algos: list[int | str] = [1, 8]
    """Algorithms 1–8 or their names; validated into their codes."""
    tasks: list[str] = Field(default_factory=lambda: ["diagonal-fold"])
    modes: list[str] = Field(default_factory=lambda: ["simple"])
    demo_episodes: list[int] = Field(default_factory=lambda: [20])
    sources: list[str] = Field(default_factory=lambda: ["nmpc"])
    seeds: list[int] = Field(default_factory=lambda: [0, 1, 2])
    engines: list[str] = [DEFAULT_ENGINE]
    """The cloth's physics (`hgcr train --engine`): pybullet, or mujoco, whose layers collide."""

    @field_validator("algos")
    @classmethod
    def _algos(cls, v: list[int | str]) -> list[int]:
        return [variant(a).code for a in v]

    @field_validator("tasks", "modes", "sources", "engines")
    @classmethod
    def _known(cls, v: list[str], info) -> list[str]:
        allowed, what = {"tasks": (sorted(TASKS), "task"), "modes": (list(MODES), "mode"),
                         "sources": (list(SOURCES), "demonstration source"),
                         "engines": (list(ENGINES), "engine")}[info.field_name]
        for x in v:
            if x not in allowed:
                raise ValueError(f"unknown {what} {x!r}; expected one of {allowed}")
        return v

    @field_validator("demo_episodes")
    @classmethod
    def _episodes(cls, v: list[int]) -> list[int]:
        if any(n < 1 for n in v):
            raise ValueError(f"demo_episodes must be ≥ 1, got {v}")
        return v


    def model_post_init(self, _context: Any) -> None:
        if any(e != DEFAULT_ENGINE for e in self.engines) and set(self.sources) - {"nmpc"}:
            raise ValueError(f"engine(s) {[e for e in self.engines if e != DEFAULT_ENGINE]} need NMPC "
                             f"demonstrations: the {sorted(set(self.sources) - {'nmpc'})} source(s) script "
                             "PyBullet's cloth only")


class NMPCOptions(BaseModel):
    """`hgcr nmpc collect` options for one task's dataset (unset: the task's `DemoConfig`)."""

    model_config = ConfigDict(extra="forbid")

    grasp: Literal["force", "deficit"] | None = None
    delta_rule: Literal["forces", "zero"] | None = None
    deficit_choices: int | None = Field(None, ge=1, le=8)
    overshoot: float | None = Field(None, ge=0.0, le=0.3)
    placement: Literal["forces", "outward"] | None = None
    """Where the grasped particle goes (``--placement``; outward: the flattening teacher the learner can
    clone, docs/training.md "What limits flattening")."""
    max_steps: int | None = Field(None, ge=1)
    stop: bool | None = None
    """False: act until the env ends an episode (``--no-stop``)."""

    def args(self) -> list[str]:
        out: list[str] = []
        for name in ("grasp", "delta_rule", "deficit_choices", "overshoot", "placement", "max_steps"):
            value = getattr(self, name)
            if value is not None:
                out += [f"--{name.replace('_', '-')}", f"{value:g}" if isinstance(value, float) else str(value)]
        if self.stop is not None:
            out.append("--stop" if self.stop else "--no-stop")
        return out


class DemoSettings(BaseModel):
    """How the grid's demonstration datasets are made (one per task, source and engine, in DIR/demos/)."""

    model_config = ConfigDict(extra="forbid", use_attribute_docstrings=True)

    seed: int = 0
    """Episode i of a dataset starts from seed + i."""
    nmpc_attempts: dict[str, float] = Field(default_factory=lambda: {"diagonal-fold": 1.5, "axis-fold": 1.5,
                                                                     "flatten": 2.0})
    """NMPC episodes tried per episode needed, by task (it keeps those above r_ts, the best N of them;
    docs/nmpc.md: 100 %, 95 % and 55 % kept)."""

    nmpc: dict[str, NMPCOptions] = Field(default_factory=dict)
    """NMPC options by task, or by ``<task>@<engine>`` for one engine's dataset (which wins over the
    task's): e.g. ``flatten@mujoco: {delta_rule: zero, grasp: deficit, deficit_choices: 3,
    overshoot: 0.16, stop: false}`` (docs/nmpc.md)."""

    @field_validator("nmpc")
    @classmethod
    def _nmpc_keys(cls, v: dict[str, NMPCOptions]) -> dict[str, NMPCOptions]:
        for key in v:
            task, _, engine = key.partition("@")
            if task not in TASKS or (engine and engine not in ENGINES):
                raise ValueError(f"demos.nmpc names {key!r}; expected a task of {sorted(TASKS)}, or "
                                 f"<task>@<engine> with an engine of {list(ENGINES)}")
        return v

    def attempts(self, task: str) -> float:
        return max(float(self.nmpc_attempts.get(task, 2.0)), 1.0)

    def nmpc_options(self, task: str, engine: str) -> NMPCOptions:
        return self.nmpc.get(f"{task}@{engine}") or self.nmpc.get(task) or NMPCOptions()


class PipelineCell(BaseModel):
    """One cell trained on the distributed pipeline (`hgcr up`) instead of the reference trainer: the
    learner preloads the cell's dataset (all of it: ``demo_episodes`` must be the dataset's size),
    actors train and test against it for ``duration_s``; the report sets it beside the trainer's cell."""

    model_config = ConfigDict(extra="forbid")

    task: str = "diagonal-fold"
    mode: str = "simple"
    source: str = "nmpc"
    demo_episodes: int = Field(20, ge=1)
    algo: int = 1
    seed: int = 0
    duration_s: float = Field(900.0, gt=0)
    actors: int = Field(2, ge=1)
    engine: str = DEFAULT_ENGINE

    @field_validator("algo", mode="before")
    @classmethod
    def _algo(cls, v: int | str) -> int:
        return variant(v).code

    def model_post_init(self, _context: Any) -> None:
        Block(algos=[self.algo], tasks=[self.task], modes=[self.mode], sources=[self.source],
              engines=[self.engine])  # names checked

    def cell(self) -> Cell:
        """The reference trainer's cell this one is compared with."""
        return Cell(self.algo, self.task, self.mode, self.demo_episodes, self.source, self.seed, self.engine)

    @property
    def dataset(self) -> tuple[str, str, str]:
        return self.cell().dataset

    @property
    def id(self) -> str:
        return "pipeline-" + self.cell().id


class Grid(BaseModel):
    """A grid file (YAML or JSON)."""

    model_config = ConfigDict(extra="forbid")

    name: str = "grid"
    protocol: Protocol = Field(default_factory=Protocol)
    demos: DemoSettings = Field(default_factory=DemoSettings)
    blocks: list[Block] = Field(min_length=1)
    pipeline: list[PipelineCell] = Field(default_factory=list)
    """Cells that also run on `hgcr up` (one per task, the issue's check that the two agree)."""
    workers: int | None = Field(None, ge=1)
    """Cells run at once; default: one per CPU core (each cell is single-threaded)."""

    @classmethod
    def load(cls, path: Path) -> Grid:
        if not Path(path).is_file():
            raise FileNotFoundError(f"grid file {path} does not exist")
        try:
            data = yaml.safe_load(Path(path).read_text())
        except yaml.YAMLError as e:
            raise ValueError(f"{path} is not valid YAML: {e}") from None
        if not isinstance(data, dict):
            raise ValueError(f"{path} must hold a mapping (name, protocol, demos, blocks)")
        return cls.model_validate(data)

    def cells(self) -> list[Cell]:
        seen: dict[str, Cell] = {}
        for b in self.blocks:
            for task in b.tasks:
                for mode in b.modes:
                    for n in b.demo_episodes:
                        for source in b.sources:
                            for algo in b.algos:
                                for seed in b.seeds:
                                    for engine in b.engines:
                                        c = Cell(int(algo), task, mode, n, source, seed, engine)
                                        seen.setdefault(c.id, c)
        return list(seen.values())

    def datasets(self) -> dict[tuple[str, str, str], int]:
        """(task, source, engine) → how many demonstration episodes the largest cell needs."""
        out: dict[tuple[str, str, str], int] = {}
        for c in self.cells() + [p.cell() for p in self.pipeline]:
            out[c.dataset] = max(out.get(c.dataset, 0), c.demo_episodes)
        return out

    def model_post_init(self, _context: Any) -> None:
        sizes = self.datasets()
        for p in self.pipeline:
            if p.demo_episodes != sizes[p.dataset]:
                raise ValueError(f"pipeline cell {p.id}: the learner preloads the whole "
                                 f"{task_label(p.task, p.engine)}/{p.source} dataset ({sizes[p.dataset]} "
                                 f"episodes), so demo_episodes must be {sizes[p.dataset]}, not {p.demo_episodes}")

    def protocol_key(self) -> str:
        """A digest of what makes results comparable: the protocol, the demonstration settings and the
        hyperparameters the cells train with (the defaults of this version under the grid's ``set``)."""
        from common.algo.hgcr import HGCRConfig, comparable

        # hyperparameters added since, at the value that does what the code did before them, are left
        # out, so a folder run before them still resumes (`common.algo.hgcr.LATER_DEFAULTS`)
        hyper = comparable(HGCRConfig().model_dump())
        # and the tasks' own λ_bc (`TaskSpec.lambda_bc`), which a cell of that task trains with
        hyper["task_lambda_bc"] = {t: s.lambda_bc for t, s in sorted(TASKS.items()) if s.lambda_bc is not None}
        demos = self.demos.model_dump(exclude={"nmpc"} if not self.demos.nmpc else set())  # (added later: none)
        blob = json.dumps({"protocol": self.protocol.model_dump(exclude={"heldout_episodes"}), "demos": demos,
                           "hyperparameters": hyper}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Cell:
    algo: int
    task: str
    mode: str
    demo_episodes: int
    source: str
    seed: int
    engine: str = DEFAULT_ENGINE

    @property
    def experiment(self) -> str:
        """The cell's experiment (what the paper's tables have a column for): all but algo and seed."""
        return f"{task_label(self.task, self.engine)}/{self.mode}/{self.source}-{self.demo_episodes}"

    @property
    def id(self) -> str:
        """The cell's folder name (the engine's only where it is not the default, so that the folders of
        grids run before engines were an axis resume)."""
        return cell_id(self.task, self.mode, self.source, self.demo_episodes, self.algo, self.seed, self.engine)

    @property
    def dataset(self) -> tuple[str, str, str]:
        """Which of the grid's datasets the cell trains on."""
        return self.task, self.source, self.engine

    def as_dict(self) -> dict[str, Any]:
        return {"algo": self.algo, "task": self.task, "mode": self.mode, "demo_episodes": self.demo_episodes,
                "source": self.source, "seed": self.seed, "engine": self.engine}


def cell_id(task: str, mode: str, source: str, demo_episodes: int, algo: int, seed: int,
            engine: str = DEFAULT_ENGINE) -> str:
    suffix = "" if engine == DEFAULT_ENGINE else f"-{engine}"
    return f"{task}-{mode}-{source}{demo_episodes}-a{algo}-s{seed}{suffix}"
