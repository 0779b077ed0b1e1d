"""`hgcr bench NAME`: one settings model per benchmark, the command line made from it (``--help``,
``HGCR_BENCH_*`` variables, ``--config``), and what it runs. The benchmarks' own modules load on
``run``, so that ``--help`` and a refused setting cost no torch import."""

from __future__ import annotations

from pathlib import Path
from typing import Any, ClassVar, Literal

from pydantic import Field, field_validator
from pydantic_settings import SettingsConfigDict

from common.tasks.spec import TaskName
from services.commands.settings import ToolSettings

BenchName = Literal["bus", "sim", "learner", "pipeline", "nmpc", "nmpc-flatten", "perception"]


class BenchSettings(ToolSettings):
    """A benchmark's settings: a tool under ``HGCR_BENCH_*``."""

    model_config = SettingsConfigDict(env_prefix="HGCR_BENCH_")


class AllBench(BenchSettings):
    """Every benchmark (bus, sim, learner, pipeline, nmpc, nmpc-flatten, perception), one after another,
    one JSON file. Run it with nothing else on the machine: the figures time the cores."""

    out: Path = Field(Path("bench.json"), description="Where the JSON file of every figure goes.")
    only: list[BenchName] = Field(default_factory=list, description="Run only these benchmarks (repeatable).")

    def run(self) -> dict[str, Any]:
        from services.bench import all as allbench

        return allbench.run(tuple(self.only) or allbench.BENCHES, self.out)

    def exit_code(self, result: dict[str, Any]) -> int:
        return 1 if result["failed"] else 0  # a benchmark that did not finish


class BusBench(BenchSettings):
    """Codec encode+decode rate vs the two-process Zenoh rate for a flatten transition."""

    codec_messages: int = Field(50_000, ge=1, description="Round trips for the codec rate.")
    bus_messages: int = Field(200_000, ge=1, description="Messages for the two-process bus rate.")
    status: ClassVar[str] = "measuring codec and bus rates…"

    def run(self) -> dict[str, Any]:
        from services.bench import bus

        return bus.run(self.codec_messages, self.bus_messages)


class SimBench(BenchSettings):
    """Simulator speed: ms per physics step and seconds per grasp-and-place action."""

    actions: int = Field(10, ge=1, description="Time at least this many oracle actions (whole episodes).")
    task: TaskName = Field("diagonal-fold", description="The task.")
    status: ClassVar[str] = "timing {actions} oracle actions…"

    def run(self) -> dict[str, Any]:
        from services.bench import physics

        return physics.bench(self.actions, self.task)


class NMPCBench(BenchSettings):
    """Solve time of the production NMPC against a straightforward Opti/MX formulation."""

    task: TaskName = Field("diagonal-fold", description="The task.")
    starts: int = Field(6, ge=1, description="Start states: those the NMPC meets in episodes from seed 0, 1, …")
    horizon: int | None = Field(None, ge=1, description="H_p (default: the controller's).")
    flatten_target: str | None = Field(None, description="Flattening cost: square (the default), shape or diagonals.")

    @field_validator("flatten_target")
    @classmethod
    def _a_target(cls, name: str | None) -> str | None:
        from common.nmpc.problem import as_flatten_target  # (CasADi loads only for this flag)

        return None if name is None else as_flatten_target(name)

    def run(self) -> dict[str, Any]:
        from services.bench import nmpc_solve

        return nmpc_solve.bench(self.task, self.starts, self.horizon, flatten_target=self.flatten_target)


class PerceptionBench(BenchSettings):
    """Camera pipeline per 640×480 sim frame: detection to s_t, LK tracking, stream fps (one core)."""

    task: TaskName = Field("diagonal-fold", description="The task.")
    episodes: int = Field(4, ge=1, description="Oracle episodes whose frames are timed.")
    repeats: int = Field(20, ge=1, description="Passes over the frames.")
    status: ClassVar[str] = "rendering {episodes} oracle episodes, timing detection and tracking…"

    def run(self) -> dict[str, Any]:
        from services.bench import perception

        return perception.bench(self.task, self.episodes, self.repeats)


class LearnerBench(BenchSettings):
    """HGCR-DDPG updates/s: batched implementation vs a plain per-module loop of the same losses."""

    updates: int = Field(300, ge=10, description="Updates timed per implementation.")
    task: TaskName = Field("diagonal-fold", description="The task.")
    depth: int = Field(50, ge=1, description="Hidden layers per network.")
    width: int = Field(16, ge=1, description="Units per hidden layer.")
    status: ClassVar[str] = "timing {updates} updates of each implementation…"

    def run(self) -> dict[str, Any]:
        from services.bench import updates

        return updates.run(self.updates, self.task, self.depth, self.width)


class PipelineBench(BenchSettings):
    """Learner ingest and recorder rates from N synthetic actors, weights fan-out latency, raw Zenoh rate."""

    actors: int = Field(8, ge=1, description="Synthetic actor processes.")
    seconds: float = Field(10.0, ge=1, description="How long the actors send.")
    batch: int = Field(64, ge=1, le=4096, description="Most transitions per message, as actors pack them "
                       "(episodes of 10 close a batch; 1: one message per transition).")
    subscribers: int = Field(16, ge=1, description="Weights subscribers.")
    window: int = Field(4096, ge=1, description="Each actor's credit window in transitions (it caps an actor "
                        "at window / 0.2 s).")
    status: ClassVar[str] = "{actors} synthetic actors → learner + recorder, then weights to {subscribers} subscribers…"

    def run(self) -> dict[str, Any]:
        from services.bench import pipeline

        return pipeline.run(self.actors, self.seconds, self.subscribers, batch=self.batch, window=self.window)


BENCHES: dict[str, type[BenchSettings]] = {"all": AllBench, "bus": BusBench, "sim": SimBench, "nmpc": NMPCBench,
                                           "perception": PerceptionBench, "learner": LearnerBench,
                                           "pipeline": PipelineBench}
"""`hgcr bench NAME` → its settings."""
