"""The one-shot tools' settings: one model per command (`hgcr replay`, `log …`, `real dry-run`,
`calibrate`, `secure init`, …), its command line made from it (``--help``, ``HGCR_TOOL_*`` variables,
``--config``), and what it runs. `hgcr router`'s model alone is not a `Settings` (its ``--config`` is
the router's file). The tools' own modules load on ``run``, so that ``--help`` and a refused setting
import nothing heavy."""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any, ClassVar

from pydantic import Field
from pydantic_settings import BaseSettings, CliPositionalArg, SettingsConfigDict

from common.settings import Settings
from common.tasks.spec import TaskName

CELL_HELP = ("A secured cell's folder (`hgcr secure init`): the router runs its router.json5 (TLS, users, access "
             "control) instead of --listen, and every process connects as its service's user.")


class Tool(ABC):
    """What a command's model does: a run that returns its result, the exit code that result means
    (0 unless the tool's verdict is a failure), and the line the terminal shows while it runs (a
    format string over the settings, e.g. ``"{task}"``; empty: no line)."""

    status: ClassVar[str] = ""

    @abstractmethod
    def run(self) -> dict[str, Any]: ...

    def exit_code(self, result: dict[str, Any]) -> int:
        return 0


class ToolSettings(Tool, Settings):
    """A tool's settings: `Settings` under ``HGCR_TOOL_*``."""

    model_config = SettingsConfigDict(env_prefix="HGCR_TOOL_")


class ReplaySettings(ToolSettings):
    """Republish MCAP logs onto Zenoh with their original timing (reliable, blocking publishers)."""

    files: CliPositionalArg[list[Path]] = Field(description="MCAP logs, played in the order given.")
    topics: str = Field("hgcr/**", description="Zenoh key expression of the channels to play.")
    speed: float = Field(1.0, gt=0, description="Playback rate (2 = twice as fast).")
    as_fast_as_possible: bool = Field(False, description="Ignore the log's timing.")
    start: float = Field(0.0, ge=0, description="Skip the first S seconds of the log.")
    loop: bool = Field(False, description="Play again from the start until Ctrl-C.")
    run_name: str | None = Field(None, alias="run", description="Publish under hgcr/<run>/ instead of the "
                                 "recorded run.")
    connect: list[str] = Field(default_factory=list, description="Router endpoint(s) to publish to, e.g. "
                               "tcp/10.0.0.5:7447 (repeatable; default: ZENOH_CONNECT, else tcp/127.0.0.1:7447).")

    def run(self) -> dict[str, Any]:
        from common.bus.config import BusSettings
        from services.commands import replay

        bus = BusSettings.from_env()
        if self.connect:
            bus = bus.model_copy(update={"connect": list(self.connect)})
        return replay.replay(self.files, self.topics, self.speed, self.as_fast_as_possible, self.start, self.loop,
                             self.run_name, bus=bus)


class LogInfoSettings(ToolSettings):
    """Messages per key, time span, metadata, and whether the file is complete."""

    file: CliPositionalArg[Path] = Field(description="An MCAP log.")

    def run(self) -> dict[str, Any]:
        from services.commands import logs

        return logs.info(self.file)


class LogVerifySettings(ToolSettings):
    """Check every sender's seq: gaps on reliable keys (transitions, episodes) are the verdict and exit 1;
    skipped seqs on best-effort keys (acks, metrics, weights) are drops by design, reported apart."""

    files: CliPositionalArg[list[Path]] = Field(description="MCAP logs of one run, in order.")

    def run(self) -> dict[str, Any]:
        from services.commands import logs

        return logs.verify(self.files)

    def exit_code(self, result: dict[str, Any]) -> int:
        return 0 if result["ok"] else 1


class LogRecoverSettings(ToolSettings):
    """Rewrite every readable message of a cut-off log into a complete MCAP file."""

    src: CliPositionalArg[Path] = Field(description="A cut-off MCAP log (its writer was killed).")
    dst: CliPositionalArg[Path] = Field(description="Where the repaired, complete file goes.")

    def run(self) -> dict[str, Any]:
        from services.commands import logs

        return logs.recover(self.src, self.dst)


class LogExportSettings(ToolSettings):
    """JSON channels with jsonschema (Foxglove cannot decode msgpack); camera frames as foxglove.CompressedImage."""

    src: CliPositionalArg[Path] = Field(description="An MCAP log of this project (msgpack channels).")
    foxglove: Path = Field(description="Write a Foxglove-readable MCAP here.")

    def run(self) -> dict[str, Any]:
        from services.commands import logs

        return logs.export_foxglove(self.src, self.foxglove)


class DryRunSettings(ToolSettings):
    """The whole real path with the simulated UR5e (gateway → camera → perception → robot actor), then the
    same policy in the plain env on the same start states: rewards side by side, transitions counted."""

    checkpoint: Path = Field(description="A policy checkpoint (hgcr train's checkpoint.pt, or learner.pt).")
    task: TaskName = Field("diagonal-fold", description="The task.")
    episodes: int = Field(5, ge=1, description="Robot episodes (each a test episode).")
    seed: int = Field(0, description="Root seed of the start states.")
    out: Path = Field(Path("runs/dry-run"), description="Logs, process logs, dry_run.json.")
    listen: str = Field("tcp/127.0.0.1:7447", description="Where the embedded router listens.")
    noise_floor: float = Field(0.0, ge=0.0, le=0.05, description="σ (m): also run the plain env with this noise on "
                               "the endpoints the policy sees, to show how far single episodes move for "
                               "millimetres of state error alone.")
    cell: Path | None = Field(None, description=CELL_HELP)
    overwrite: bool = Field(False, description="Replace the run already in --out (else refused).")

    def run(self) -> dict[str, Any]:
        from services.commands import dryrun

        return dryrun.dry_run(self.checkpoint, self.task, self.episodes, self.out, self.seed, self.listen,
                              self.noise_floor, self.cell, self.overwrite)


class CalibrateSettings(ToolSettings):
    """Eye-to-hand calibration: the robot shows the board on its flange to the camera from several poses;
    cv2.calibrateHandEye gives the camera's pose in the robot base frame, with its residual."""

    out: Path = Field(description="Where the camera pose file goes (read by `hgcr perception --camera-pose`).")
    run_name: str = Field("default", alias="run", description="The run the gateway and the camera are on.")
    robot: str = Field("ur5e", description="The gateway's robot id.")
    camera: str = Field("top", description="The camera id (camera/<camera>/… on the bus).")
    poses: int = Field(12, ge=3, description="Calibration poses.")
    centre: tuple[float, float, float] = Field((-0.35, 0.0, 0.35), description="Where the poses are centred (m), "
                                               "as a JSON list: '[-0.35, 0, 0.35]'.")
    tilt: float = Field(0.6, ge=0.05, description="Largest tilt of a pose from tool-down (rad).")
    inner: tuple[int, int] = Field((7, 5), description="Inner corners of the chessboard (columns, rows), as a "
                                   "JSON list: '[7, 5]'.")
    square: float = Field(0.025, ge=0.001, description="Side of a chessboard square (m).")

    def run(self) -> dict[str, Any]:
        from services.commands import calibrate

        try:
            return calibrate.calibrate(self.run_name, self.robot, self.camera, self.out, self.poses, self.centre,
                                       self.tilt, self.inner, self.square)
        except RuntimeError as e:  # the robot or the camera refused: a reason, exit 2
            raise ValueError(str(e)) from None


class SecureInitSettings(ToolSettings):
    """A CA, the router's certificate, a password per service user, and a router configuration that
    admits only those users and lets only the learner put weights and only the robot actor command the robot."""

    folder: CliPositionalArg[Path] = Field(description="A new, empty folder for the cell's keys and configuration.")
    host: list[str] = Field(["localhost", "127.0.0.1"], description="Names and addresses the router is reached "
                            "at (certificate names; repeatable).")
    port: int = Field(7448, ge=1, le=65535, description="The router's TLS port.")

    def run(self) -> dict[str, Any]:
        from services.commands import secure

        return secure.init(self.folder, self.host, self.port)


class PingSettings(ToolSettings):
    """Exit 0 when a message goes from one client session to another through the router, else 1 naming
    why: a healthcheck the project's image holds (compose.yaml's `router` service runs from this image
    instead of eclipse/zenoh's, which has wget and the REST plugin)."""

    connect: list[str] = Field(default_factory=list, description="Router endpoint(s) (repeatable; default: "
                               "ZENOH_CONNECT, else tcp/127.0.0.1:7447).")
    timeout: float = Field(3.0, ge=0.0, description="Seconds to keep trying.")

    def run(self) -> dict[str, Any]:
        from services.commands import cell

        return cell.ping(self.connect, self.timeout)


class RealStopSettings(ToolSettings):
    """Stop the robot: the running move ends, nothing admitted starts, and the stop latches."""

    robot: str = Field("ur5e", description="The robot id (robot/<robot>/stop).")
    run_name: str = Field("default", alias="run", description="The run the gateway is on.")
    reason: str = Field("operator", description="Why: logged by the gateway and named in every refusal.")

    def run(self) -> dict[str, Any]:
        from services.commands import cell

        return cell.stop(self.run_name, self.robot, self.reason)


class RealResumeSettings(ToolSettings):
    """Clear a latched stop, on behalf of the commander that holds the robot's lease (the gripper opens
    where it is); refused while no one holds it. On a secured cell only the operator and robot-actor
    users may."""

    robot: str = Field("ur5e", description="The robot id.")
    run_name: str = Field("default", alias="run", description="The run the gateway is on.")

    def run(self) -> dict[str, Any]:
        from services.commands import cell

        return cell.resume(self.run_name, self.robot)


class ExperimentRunSettings(ToolSettings):
    """Run every unfinished cell of a grid through the reference trainer; resumes where it stopped."""

    grid: CliPositionalArg[Path] = Field(description="Grid file (YAML): protocol, demonstrations, blocks of cells.")
    out: Path = Field(description="Results folder; rerun with the same one to resume.")
    workers: int | None = Field(None, ge=1, description="Cells at once (default: one per CPU core).")

    def run(self) -> dict[str, Any]:
        from pydantic import ValidationError

        from services.experiment import runner

        try:
            return runner.run(self.grid, self.out, self.workers)
        except (RuntimeError, ValidationError) as e:  # a grid file that fails its checks: a reason, exit 2
            raise ValueError(str(e)) from None

    def exit_code(self, result: dict[str, Any]) -> int:
        return 1 if result["failed"] else 0


class ExperimentReportSettings(ToolSettings):
    """Rebuild report.md (tables, global table, source comparison, reward curves) from DIR alone."""

    out: CliPositionalArg[Path] = Field(description="A grid's results folder (`hgcr experiment run --out`).")
    mixed: bool = Field(False, description="Build it from cells of several commits or settings (refused "
                        "otherwise); the report then names them.")

    def run(self) -> dict[str, Any]:
        from services.experiment import report

        return report.report(self.out, mixed=self.mixed)


class RouterSettings(Tool, BaseSettings):
    """The project's Zenoh router (the same one `hgcr up` embeds), until SIGTERM or Ctrl-C. Not a
    `Settings`: its ``--config`` is the router's own configuration file, not a file of these settings."""

    model_config = SettingsConfigDict(env_prefix="HGCR_ROUTER_", extra="ignore", use_attribute_docstrings=True)

    listen: list[str] = Field(["tcp/0.0.0.0:7447"], description="Endpoints to listen on (repeatable).")
    config: Path | None = Field(None, description="A full router configuration (JSON5), e.g. a secured cell's "
                                "router.json5 from `hgcr secure init` (TLS, users, access control); its listeners "
                                "replace --listen.")
    connect: list[str] = Field(default_factory=list, description="Other routers to link to (repeatable; retried "
                               "while this one runs).")

    def run(self) -> dict[str, Any]:
        from services.commands import cell

        try:
            return cell.router(self.listen, self.config, self.connect)
        except RuntimeError as e:  # a port taken, a bad configuration: a reason, exit 2
            raise ValueError(str(e)) from None
