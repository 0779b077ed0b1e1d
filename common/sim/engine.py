"""What every cloth engine shares: its settings, its errors, the end effector's paths, the interface
the env, NMPC and the demonstrators rely on, and the registry that builds an engine by name.

An engine is a module with a class that satisfies `ClothEngine`, a ``record(settings)`` function
(what a dataset's metadata keeps of the engine's own settings) and ``check_recorded(metadata, what)``
(refuses a dataset recorded on another version of its cloth). Adding one is its module, one name
in `Engine` and one line in `ENGINE_MODULES`; nothing here imports an engine until it is asked for, so settings, datasets and
services that never simulate do not load PyBullet or MuJoCo.
"""

from __future__ import annotations

import importlib
import importlib.util
import math
from dataclasses import dataclass, field
from typing import Any, Literal, NamedTuple, Protocol, get_args, runtime_checkable

import numpy as np

from common.tasks import CLOTH_SIDE_M, TABLE_CENTRE, TABLE_HALF

Engine = Literal["pybullet", "mujoco"]
"""The cloth engines, by name: the type of every setting that picks one."""


class EngineModule(NamedTuple):
    """Where an engine lives: its module, the class there that satisfies `ClothEngine`, the package
    it imports and the requirement to install that package by (pip's syntax)."""

    module: str
    world: str
    package: str
    requirement: str


ENGINE_MODULES: dict[str, EngineModule] = {
    "pybullet": EngineModule("common.sim.world", "ClothWorld", "pybullet", "pybullet"),
    "mujoco": EngineModule("common.sim.flex", "FlexClothWorld", "mujoco", "mujoco>=4.0"),
}
ENGINES: tuple[str, ...] = get_args(Engine)
assert set(ENGINES) == set(ENGINE_MODULES), "every engine needs its module"
DEFAULT_ENGINE: Engine = "pybullet"
"""The engine of the paper's tasks and of every dataset that records no engine."""


class SimulationError(RuntimeError):
    """The cloth simulation became unphysical (exploded or flew off the table)."""


class Unreachable(ValueError):
    """The UR5e cannot reach a pose of the requested action."""


@dataclass(frozen=True)
class SimConfig:
    """Physics and motion settings; the defaults are the measured ones of docs/sim.md."""

    n: int = 9
    """Vertices per side of the cloth grid (odd: both diagonals and axes are mesh edges)."""
    side: float = CLOTH_SIDE_M
    mass: float = 0.1
    """Total cloth mass (kg), spread over the nodes."""
    spring_k: float = 40.0
    spring_c: float = 0.5
    friction: float = 1.5
    margin_frac: float = 0.2
    """Collision margin as a fraction of the mesh edge length."""
    self_collision: bool = False
    """Off by default: with it on, PyBullet's deformable contacts are not reproducible (the same
    seed and actions give different folds) and flattening explodes; see docs/sim.md."""
    dt: float = 1.0 / 240.0
    carry_speed: float = 0.2
    """Speed of the end effector along its path (m/s)."""
    arc_height: float = 0.3
    """Peak of the carry arc as a fraction of half the horizontal grasp-to-place distance."""
    min_lift: float = 0.02
    release_clearance: float = 0.003
    settle_s: float = 0.25
    grasp_radius: float = 0.025
    """Nodes within this horizontal distance of g_t can be grasped; the highest (top layer) is."""
    pinch_radius: float = 0.0
    """Also hold every node within this horizontal distance of the grasped one, as fingers that close
    on all the layers under them; 0 holds the one node. Flattening with 0.02 is measured in
    docs/training.md (the deficit NMPC's 98.2 falls to −65.8: a pinched bundle does not unfold)."""
    centre: tuple[float, float] = TABLE_CENTRE
    """Cloth centre on the table at reset."""
    table_half: float = TABLE_HALF
    """Half side of the square table workspace around `centre`."""
    ik_every: int = 4
    """Control steps between IK solves (the arm moves at 60 Hz, the cloth at 240 Hz)."""
    max_node_speed: float = 30.0
    engine: str = DEFAULT_ENGINE
    """The cloth's physics, a name of `ENGINES`: "pybullet" (common/sim/world.py) or "mujoco"
    (common/sim/flex.py, a cloth whose layers collide; measured for flattening in docs/training.md).
    Fields above that only PyBullet's cloth reads are its own (flex.py says which MuJoCo replaces)."""

    def __post_init__(self) -> None:
        if self.engine not in ENGINES:
            raise ValueError(f"unknown engine {self.engine!r}; expected one of {', '.join(ENGINES)}")

    @classmethod
    def for_task(cls, task: str, engine: str = DEFAULT_ENGINE) -> SimConfig:
        """The measured defaults of a task: flattening pulls on a higher arc (docs/sim.md)."""
        return cls(arc_height=0.6, engine=engine) if task == "flatten" else cls(engine=engine)

    @property
    def edge(self) -> float:
        return self.side / (self.n - 1)

    @property
    def margin(self) -> float:
        return self.edge * self.margin_frac


@dataclass
class GraspOutcome:
    node: int | None
    """The grasped cloth node, or None when no cloth was under g_t."""
    sim_steps: int = 0
    notes: list[str] = field(default_factory=list)


@runtime_checkable
class ClothEngine(Protocol):
    """A cloth on the table and the paper's grasp-and-place primitive, in the robot base frame."""

    config: SimConfig
    faces: np.ndarray
    """(F, 3) triangle indices into `nodes` (rendering, the flattening area)."""
    steps: int
    """Physics steps since the last reset (the cost of an episode)."""

    @property
    def corners(self) -> tuple[int, ...]:
        """The square's four corner nodes (the folds' endpoints)."""

    def reset(self, offset_xy: tuple[float, float] = (0.0, 0.0), yaw: float = 0.0) -> None:
        """A flat cloth, its centre moved by ``offset_xy`` and turned by ``yaw`` (rad)."""

    def nodes(self) -> np.ndarray:
        """(N, 3) node positions (m)."""

    def pick_node(self, g_t: np.ndarray, nodes: np.ndarray) -> int | None:
        """The node a grasp at ``g_t`` closes on (the top one within `SimConfig.grasp_radius`), if any."""

    def grasp_place(self, g_t: np.ndarray, p_p: np.ndarray) -> GraspOutcome:
        """Grasp at ``g_t``, carry to ``p_p``, release, settle."""

    def check_physics(self) -> None:
        """Raise `SimulationError` if the cloth is no longer physical."""

    def close(self) -> None:
        """Free the engine's resources; the world is unusable after."""


@runtime_checkable
class DrivenCloth(ClothEngine, Protocol):
    """A cloth engine whose gripper can be driven one physics step at a time: what the simulated robot
    (common/robot/sim.py) needs to run moveL, grip and release on it, with the arm's kinematics kept
    apart (`common.sim.world.ArmKinematics`)."""

    @property
    def held(self) -> int:
        """How many cloth nodes the gripper holds."""

    @property
    def effector(self) -> np.ndarray:
        """Where the end effector was last driven (m)."""

    def approach(self, point: np.ndarray) -> None:
        """Bring the open gripper to ``point`` from above, without disturbing the cloth."""

    def grasp(self, node: int, nodes: np.ndarray | None = None) -> None:
        """Close the gripper on cloth node ``node``."""

    def release(self) -> None:
        """Open the gripper."""

    def drive(self, pos: np.ndarray) -> None:
        """One physics step with the end effector at ``pos``."""

    def settle(self, seconds: float) -> None:
        """Let the cloth rest for ``seconds``, then check it is still physical."""


def check_engine(engine: str) -> None:
    """ValueError unless ``engine`` names an engine and its package is installed (says which to install)."""
    if engine not in ENGINE_MODULES:
        raise ValueError(f"{engine!r} is not one of {', '.join(ENGINES)}")
    entry = ENGINE_MODULES[engine]
    if importlib.util.find_spec(entry.package) is None:
        raise ValueError(f"the {engine} engine needs the {entry.package} package: pip install '{entry.requirement}'")


def _module(engine: str) -> Any:
    check_engine(engine)
    return importlib.import_module(ENGINE_MODULES[engine].module)


def make_world(config: SimConfig) -> ClothEngine:
    """The world of ``config.engine``."""
    return getattr(_module(config.engine), ENGINE_MODULES[config.engine].world)(config)


def engine_record(engine: str, settings: Any = None) -> dict[str, str]:
    """What a dataset's metadata records of the engine's own settings beyond its name (``settings``:
    the engine's own settings object, default today's; PyBullet's cloth is `SimConfig`'s, whose
    defaults datasets have always had, so it records nothing)."""
    return dict(_module(engine).record(settings))


def check_recorded(engine: str, metadata: dict[str, str], what: str) -> None:
    """ValueError unless ``what``, recorded on ``engine`` (``metadata``: its dataset record), was
    recorded on the cloth this install simulates (for MuJoCo its settings and version)."""
    _module(engine).check_recorded(metadata, what)


def line_path(c: SimConfig, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Straight from ``start`` to ``end`` at `carry_speed`, one point per physics step, eased."""
    dist = float(np.linalg.norm(end - start))
    count = max(int(dist / c.carry_speed / c.dt), 2)
    s = _ease(np.linspace(0, 1, count + 1)[1:])
    return start + (end - start) * s[:, None]


def arc_path(c: SimConfig, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """Half-ellipse from ``start`` to ``end`` over their midpoint: the path of a fold's free corner
    around the crease, which keeps the cloth between them slack instead of dragging it."""
    d = float(np.linalg.norm((end - start)[:2]))
    height = max(c.arc_height * d / 2, c.min_lift)
    length = math.pi / 2 * (d / 2 + height)
    count = max(int(length / c.carry_speed / c.dt), 2)
    theta = np.pi * _ease(np.linspace(0, 1, count + 1)[1:])
    path = start + (end - start) * ((1 - np.cos(theta)) / 2)[:, None]
    path[:, 2] += height * np.sin(theta)
    return path


def _ease(s: np.ndarray) -> np.ndarray:
    """Smoothstep: zero velocity at both ends of a move."""
    return s * s * (3 - 2 * s)
