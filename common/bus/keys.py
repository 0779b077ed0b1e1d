"""The key space of docs/architecture.md as functions: every key a service puts or subscribes to comes from here.

Everything of one run lives under ``hgcr/<run>/`` so that several runs share one router.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "hgcr"
SOURCES = ("actor", "demo", "robot")
"""Who produced a transition: a PyBullet actor, a demonstration worker (NMPC, oracle, human), a robot."""
CAMERA_STREAMS = ("color", "depth", "info")
ROBOT_CHANNELS = ("command", "move", "result", "state", "stop", "reset", "lease", "resume")
"""``reset`` is a queryable of simulated cells only: a new start state by seed (``?seed=N``);
``lease`` and ``resume`` are the gateway's queryables for its one commander (`common.robot.lease`)."""

_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]+$")


def _chunk(what: str, value: str) -> str:
    if not isinstance(value, str) or not _CHUNK.match(value):
        raise ValueError(f"{what} {value!r} must be a non-empty name of letters, digits, '_', '.', '-'")
    return value


def _one_of(what: str, value: str, allowed: tuple[str, ...]) -> str:
    if value not in allowed:
        raise ValueError(f"{what} {value!r} is not one of {allowed}")
    return value


def run_prefix(run: str) -> str:
    return f"{ROOT}/{_chunk('run', run)}"


def run_all(run: str) -> str:
    """Everything of a run (what the recorder subscribes to)."""
    return f"{run_prefix(run)}/**"


def transitions(run: str, source: str, worker: str) -> str:
    return f"{run_prefix(run)}/transitions/{_one_of('source', source, SOURCES)}/{_chunk('worker', worker)}"


def transitions_all(run: str, source: str | None = None) -> str:
    if source is None:
        return f"{run_prefix(run)}/transitions/**"
    return f"{run_prefix(run)}/transitions/{_one_of('source', source, SOURCES)}/*"


def episodes(run: str, source: str, worker: str) -> str:
    return f"{run_prefix(run)}/episodes/{_one_of('source', source, SOURCES)}/{_chunk('worker', worker)}"


def episodes_all(run: str) -> str:
    return f"{run_prefix(run)}/episodes/**"


def acks(run: str, source: str, worker: str) -> str:
    """The learner's acknowledgement of one sender's transitions (its flow-control credit)."""
    return f"{run_prefix(run)}/acks/{_one_of('source', source, SOURCES)}/{_chunk('worker', worker)}"


def acks_for(transitions_key: str) -> str:
    """The ack key that answers a ``transitions/<source>/<worker>`` key."""
    k = parse(transitions_key)
    if k.family != "transitions" or len(k.parts) != 2:
        raise ValueError(f"{transitions_key!r} is not a transitions/<source>/<worker> key")
    return acks(k.run, *k.parts)


def weights(run: str) -> str:
    return f"{run_prefix(run)}/weights"


def weights_latest(run: str) -> str:
    return f"{run_prefix(run)}/weights/latest"


def weights_pretrained(run: str) -> str:
    """Queryable of the learner: the weights of the end of its pre-training (none before)."""
    return f"{run_prefix(run)}/weights/pretrained"


def evaluations(run: str, worker: str) -> str:
    """One evaluator's results: a policy's figures over the held-out starts, one message each."""
    return f"{run_prefix(run)}/evaluations/{_chunk('worker', worker)}"


def evaluations_all(run: str) -> str:
    return f"{run_prefix(run)}/evaluations/*"


def metrics(run: str, service: str, worker: str) -> str:
    return f"{run_prefix(run)}/metrics/{_chunk('service', service)}/{_chunk('worker', worker)}"


def metrics_all(run: str) -> str:
    return f"{run_prefix(run)}/metrics/**"


def config(run: str, service: str, worker: str) -> str:
    """The settings one process runs with (put once at start, and queryable): hyperparameters, seeds."""
    return f"{run_prefix(run)}/config/{_chunk('service', service)}/{_chunk('worker', worker)}"


def config_all(run: str) -> str:
    return f"{run_prefix(run)}/config/**"


def camera(run: str, cam: str, stream: str) -> str:
    return f"{run_prefix(run)}/camera/{_chunk('camera', cam)}/{_one_of('stream', stream, CAMERA_STREAMS)}"


def perception_state(run: str, cam: str) -> str:
    return f"{run_prefix(run)}/perception/{_chunk('camera', cam)}/state"


def perception_detect(run: str, cam: str) -> str:
    """Queryable of the perception service: detect and number the endpoints afresh (an episode's start)."""
    return f"{run_prefix(run)}/perception/{_chunk('camera', cam)}/detect"


def robot(run: str, name: str, channel: str) -> str:
    return f"{run_prefix(run)}/robot/{_chunk('robot', name)}/{_one_of('channel', channel, ROBOT_CHANNELS)}"


def worker_token(run: str, kind: str, worker: str) -> str:
    """Liveliness token of one process: ``workers/<kind>/<id>``."""
    return f"{run_prefix(run)}/workers/{_chunk('kind', kind)}/{_chunk('worker', worker)}"


def workers_all(run: str) -> str:
    return f"{run_prefix(run)}/workers/**"


RELIABLE_FAMILIES = ("transitions", "episodes", "evaluations")
"""Families put reliably with BLOCK congestion control: a gap in their ``seq`` is data lost."""
RELIABLE_ROBOT_CHANNELS = ("result",)
"""The gateway's results are reliable too; its other channels are commands or latest-wins state."""


def delivery(key: str | Key) -> str:
    """``"reliable"`` for a key whose every message must arrive (transitions, episodes, evaluations,
    robot results), ``"best-effort"`` for latest-wins keys (weights, metrics, acks, camera, states),
    where a skipped ``seq`` is a drop by design. Raises ValueError for a key outside the key space."""
    k = key if isinstance(key, Key) else parse(key)
    if k.family in RELIABLE_FAMILIES or (k.family == "robot" and k.parts and k.parts[-1] in RELIABLE_ROBOT_CHANNELS):
        return "reliable"
    return "best-effort"


@dataclass(frozen=True)
class Key:
    """A parsed key: its run, its family (``transitions``, ``weights``, ...) and the rest."""

    run: str
    family: str
    parts: tuple[str, ...]

    @property
    def sender(self) -> str:
        """``<source>/<worker>`` for transitions and episodes, the rest of the key otherwise."""
        return "/".join(self.parts)


def family(key: str) -> str:
    """The family of ``key`` (``transitions``, ``metrics``, ...), or "" for a key outside the key space."""
    try:
        return parse(key).family
    except ValueError:
        return ""


def parse(key: str) -> Key:
    """Split a concrete key of this key space, or raise ValueError naming what is wrong."""
    pieces = str(key).split("/")
    if len(pieces) < 3 or pieces[0] != ROOT:
        raise ValueError(f"key {key!r} is not under {ROOT}/<run>/")
    return Key(run=pieces[1], family=pieces[2], parts=tuple(pieces[3:]))
