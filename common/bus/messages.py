"""Every message kind on the bus, its fields, and its validation: the one place that defines them.

Wire format (docs/architecture.md, "Messages"): a msgpack map with ``kind`` (the tag), ``v`` (schema version),
``seq`` (how many messages this sender put on this key before this one), ``t`` (sender wall time, ns)
and the kind's own fields. Arrays travel as ``{dtype, shape, data}`` maps holding raw little-endian
bytes, never as lists of floats.

Messages are msgspec Structs: msgspec parses and type-checks the map in C, and each kind's
``__post_init__`` checks what types alone cannot (shapes, dtypes, finiteness, ranges). The same checks
run when a message is built in Python and when one is decoded, so a sender cannot put what a receiver
would reject. `decode` turns any failure into `MessageError`, whose text names the field.
"""

from __future__ import annotations

import hashlib
import math
from types import UnionType
from typing import Any, ClassVar, Final, Literal, NamedTuple

import msgspec
import numpy as np

from common.records import POLICY_SCRIPTED, EpisodeRecord, TransitionRecord
from common.tasks import PLACEMENT_FRAMES, TASKS, ActionScale

SCHEMA_VERSION: Final = 2
"""What senders stamp. v2 added `Transition.advanced` and typed policy fields on `Weights`; receivers
still decode v1 (logs written before), filling those fields as a v1 receiver would have derived them."""
SCHEMA_VERSIONS = (1, 2)

MAX_PAYLOAD_BYTES = 16 * 1024 * 1024
"""Upper bound on any payload; camera frames are the largest messages (a 1280x720 PNG is ~2 MB)."""
MAX_STR = 256
"""Upper bound on identifier strings (task names, episode ids, camera names, error texts: 4096)."""



class MessageError(ValueError):
    """A payload that is not a valid bus message. The text names the offending field.

    Receivers catch exactly this, count it, log it, and carry on with the next message.
    """


# --- arrays --------------------------------------------------------------------------------------

_WIRE_DTYPES = {
    np.dtype(d).str: np.dtype(d)
    for d in ("<f4", "<f8", "<i4", "<i8", "|u1", "<u2", "|b1")
}


class ArraySpec(NamedTuple):
    """What an array field must hold: dtype, shape (``None`` = any length on that axis), finiteness."""

    dtype: np.dtype
    shape: tuple[int | None, ...]
    finite: bool = True


F32 = np.dtype("<f4")
F64 = np.dtype("<f8")


def _enc_hook(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        if obj.dtype.str not in _WIRE_DTYPES:
            raise MessageError(f"dtype {obj.dtype} cannot travel on the bus")
        return {"dtype": obj.dtype.str, "shape": list(obj.shape), "data": obj.tobytes()}
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")  # msgspec's "unsupported type"


_ARRAY_KEYS = frozenset(("dtype", "shape", "data"))


def _dec_hook(tp: type, obj: Any) -> Any:
    if tp is np.ndarray:
        if type(obj) is not dict or obj.keys() != _ARRAY_KEYS:
            raise ValueError("array must be a map with exactly `dtype`, `shape`, `data`")
        dtype = _WIRE_DTYPES.get(obj["dtype"]) if type(obj["dtype"]) is str else None
        if dtype is None:
            raise ValueError(f"array dtype {obj['dtype']!r} is not one of {sorted(_WIRE_DTYPES)}")
        shape, data = obj["shape"], obj["data"]
        if type(shape) is not list or len(shape) > 4:
            raise ValueError(f"array shape {shape!r} is not a list of at most 4 sizes")
        size = 1
        for n in shape:  # (a plain loop: a generator costs more than the rest of this hook)
            if type(n) is not int or not 0 <= n <= MAX_PAYLOAD_BYTES:
                raise ValueError(f"array shape {shape!r} is not a list of at most 4 sizes")
            size *= n
        if type(data) is not bytes:
            raise ValueError("array data must be raw bytes")
        if size * dtype.itemsize != len(data):
            raise ValueError(f"array data holds {len(data)} bytes, shape {shape} of {dtype} needs "
                             f"{math.prod(shape) * dtype.itemsize}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    raise NotImplementedError(f"cannot decode {tp}")  # msgspec's "unsupported type"


def _check_array(name: str, value: Any, spec: ArraySpec) -> None:
    if type(value) is not np.ndarray:
        raise ValueError(f"field `{name}` must be an array, got {type(value).__name__}")
    if value.dtype is not spec.dtype and value.dtype != spec.dtype:
        raise ValueError(f"field `{name}` must have dtype {spec.dtype.str}, got {value.dtype.str}")
    shape = value.shape
    if shape != spec.shape:
        bad = len(shape) != len(spec.shape)
        if not bad:
            for g, w in zip(shape, spec.shape):  # (a plain loop: cheaper than a generator)
                if w is not None and g != w:
                    bad = True
        if bad:
            want = tuple("N" if n is None else n for n in spec.shape)
            raise ValueError(f"field `{name}` must have shape {want}, got {shape}")
    if spec.finite and spec.dtype.kind == "f" and not _all_finite(value):
        raise ValueError(f"field `{name}` holds NaN or inf")


def _all_finite(value: np.ndarray) -> bool:
    if value.ndim == 1 and value.size <= 64:  # a Python pass over a few floats beats a numpy call
        return all(map(math.isfinite, value.tolist()))
    if value.dtype.itemsize == 4:  # one reduction: NaN or inf make the float64 sum non-finite, and
        return math.isfinite(_add_reduce(value, None, np.float64))  # float32 values cannot overflow it
    return bool(np.isfinite(value).all())


_add_reduce, _min, _max = np.add.reduce, np.minimum.reduce, np.maximum.reduce


def _check_finite(name: str, value: float) -> None:
    if not math.isfinite(value):
        raise ValueError(f"field `{name}` must be finite, got {value!r}")


def _check_str(name: str, value: str, limit: int = MAX_STR, empty: bool = False) -> None:
    if len(value) > limit:
        raise ValueError(f"field `{name}` is {len(value)} characters long, at most {limit} allowed")
    if not empty and not value:
        raise ValueError(f"field `{name}` must not be empty")


def _check_range(name: str, value: float, lo: float, hi: float | None = None) -> None:
    if value < lo or (hi is not None and value > hi):
        raise ValueError(f"field `{name}` = {value} is outside [{lo}, {'∞' if hi is None else hi}]")


# --- message kinds -------------------------------------------------------------------------------


class Message(msgspec.Struct, tag_field="kind", forbid_unknown_fields=True, kw_only=True):
    """Common header. ``seq`` and ``t`` are stamped by the sender (`common.bus.pubsub`)."""

    v: Literal[1, 2] = SCHEMA_VERSION
    seq: int = 0
    t: int = 0

    ARRAYS: ClassVar[dict[str, ArraySpec]] = {}
    FINITE: ClassVar[tuple[str, ...]] = ()
    NAMES: ClassVar[tuple[str, ...]] = ()

    def __post_init__(self) -> None:
        if self.seq < 0 or self.t < 0:
            raise ValueError("fields `seq` and `t` must be non-negative")
        for name in self.NAMES:
            _check_str(name, getattr(self, name))
        for name in self.FINITE:
            _check_finite(name, getattr(self, name))
        for name, spec in self.ARRAYS.items():
            _check_array(name, getattr(self, name), spec)
        self.check()

    def check(self) -> None:
        """Kind-specific rules beyond types, shapes and finiteness."""


def _check_task(task: str) -> int:
    spec = TASKS.get(task)
    if spec is None:
        raise ValueError(f"field `task` = {task!r} is not one of {sorted(TASKS)}")
    return spec.state_dim


class Transition(Message, tag="transition"):
    """One grasp-and-place step: s_t, a_t = (p_g, δ, p_p), r_t, s_{t+1}, done, e_t / f_t of s_{t+1},
    and whether the step significantly advanced the task (D_grasp's rule, decided where it happened)."""

    task: str
    episode: str
    step: int
    state: np.ndarray
    p_g: int
    delta: np.ndarray
    p_p: np.ndarray
    reward: float
    next_state: np.ndarray
    done: bool
    policy_version: int
    e_t: float
    f_t: float
    advanced: bool | None = None
    """Required from v2. A v1 message (an older log) gets the task's rule applied to its states."""

    ARRAYS = {
        "state": ArraySpec(F32, (None,)),
        "delta": ArraySpec(F32, (3,)),
        "p_p": ArraySpec(F32, (3,)),
        "next_state": ArraySpec(F32, (None,)),
    }
    FINITE = ("reward", "e_t", "f_t")
    NAMES = ("task", "episode")

    @classmethod
    def of(cls, record: TransitionRecord) -> Transition:
        """The message of a step record (checked as any message; ``seq`` and ``t`` are the sender's)."""
        return cls(**{name: getattr(record, name) for name in _TRANSITION_FIELDS})

    def record(self) -> TransitionRecord:
        """The step this message carries, as the domain keeps it."""
        assert self.advanced is not None  # `check` fills it in a v1 message
        return TransitionRecord(**{name: getattr(self, name) for name in _TRANSITION_FIELDS})

    def check(self) -> None:
        dim = _check_task(self.task)
        for name in ("state", "next_state"):
            if getattr(self, name).shape[0] != dim:
                raise ValueError(f"field `{name}` must have {dim} entries for task {self.task!r}")
        spec = TASKS[self.task]
        _check_range("p_g", self.p_g, 0, spec.endpoints - 1)
        _check_range("step", self.step, 0)
        _check_range("policy_version", self.policy_version, POLICY_SCRIPTED)
        if self.advanced is None:
            if self.v >= 2:
                raise ValueError("field `advanced` is required (schema v2)")
            self.advanced = spec.advanced(spec.error(self.state), self.e_t, spec.f_of(self.state), self.f_t)


_TRANSITION_FIELDS = tuple(TransitionRecord.__dataclass_fields__)

MAX_BATCH = 4096
"""Most transitions one `TransitionBatch` may carry."""
I32 = np.dtype("<i4")
I64 = np.dtype("<i8")
BOOL = np.dtype("|b1")


class TransitionBatch(Message, tag="transitions"):
    """Consecutive transitions of one sender on one key, as columns: row i is the transition with
    ``seq + i``. ``seq`` keeps counting transitions (not messages), so gap checks, acks and the credit
    window mean what they mean for single `Transition` messages, which still decode everywhere."""

    task: str
    episode: list[str]
    step: np.ndarray
    state: np.ndarray
    p_g: np.ndarray
    delta: np.ndarray
    p_p: np.ndarray
    reward: np.ndarray
    next_state: np.ndarray
    done: np.ndarray
    policy_version: np.ndarray
    e_t: np.ndarray
    f_t: np.ndarray
    advanced: np.ndarray

    ARRAYS = {
        "step": ArraySpec(I64, (None,)), "state": ArraySpec(F32, (None, None)), "p_g": ArraySpec(I32, (None,)),
        "delta": ArraySpec(F32, (None, 3)), "p_p": ArraySpec(F32, (None, 3)), "reward": ArraySpec(F64, (None,)),
        "next_state": ArraySpec(F32, (None, None)), "done": ArraySpec(BOOL, (None,)),
        "policy_version": ArraySpec(I64, (None,)), "e_t": ArraySpec(F64, (None,)), "f_t": ArraySpec(F64, (None,)),
        "advanced": ArraySpec(BOOL, (None,)),
    }
    NAMES = ("task",)

    def __len__(self) -> int:
        return len(self.episode)

    def check(self) -> None:
        dim = _check_task(self.task)
        n = len(self.episode)
        _check_range("episode (rows)", n, 1, MAX_BATCH)
        for ep in set(self.episode):  # (a batch holds one or two episodes)
            if not ep or len(ep) > MAX_STR:
                _check_str(f"episode[{self.episode.index(ep)}]", ep)
        for name in self.ARRAYS:
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"field `{name}` has {getattr(self, name).shape[0]} rows, `episode` {n}")
        if self.state.shape[1] != dim or self.next_state.shape[1] != dim:
            name = "state" if self.state.shape[1] != dim else "next_state"
            raise ValueError(f"field `{name}` must have {dim} columns for task {self.task!r}")
        spec = TASKS[self.task]
        for name, lo, hi in (("p_g", 0, spec.endpoints - 1), ("step", 0, None), ("policy_version", POLICY_SCRIPTED, None)):
            col = getattr(self, name)
            if _min(col) < lo or (hi is not None and _max(col) > hi):
                bad = int(np.flatnonzero((col < lo) | ((col > hi) if hi is not None else False))[0])
                raise ValueError(f"field `{name}[{bad}]` = {int(col[bad])} is outside [{lo}, {'∞' if hi is None else hi}]")

    @classmethod
    def of(cls, transitions: list[Transition]) -> TransitionBatch:
        """Pack transitions of one task into columns (``seq`` and ``t`` are the sender's to stamp)."""
        if not transitions:
            raise ValueError("a batch needs at least one transition")
        task = transitions[0].task
        if any(tr.task != task for tr in transitions):
            raise ValueError("a batch holds transitions of one task")
        # (np.array of same-shaped rows: a third of np.stack's cost at these sizes)
        col = lambda name, dtype=None: np.array([getattr(tr, name) for tr in transitions], dtype)  # noqa: E731
        return cls(task=task, episode=[tr.episode for tr in transitions], step=col("step", I64),
                   state=col("state"), p_g=col("p_g", I32), delta=col("delta"), p_p=col("p_p"),
                   reward=col("reward", F64), next_state=col("next_state"),
                   done=col("done", BOOL), policy_version=col("policy_version", I64), e_t=col("e_t", F64),
                   f_t=col("f_t", F64), advanced=col("advanced", BOOL))

    def rows(self) -> list[Transition]:
        """The transitions, one message each (seq = ``seq + i``, every one stamped with the batch's ``t``)."""
        out = []
        for i in range(len(self.episode)):
            out.append(Transition(
                seq=self.seq + i, t=self.t, task=self.task, episode=self.episode[i], step=int(self.step[i]),
                state=self.state[i], p_g=int(self.p_g[i]), delta=self.delta[i], p_p=self.p_p[i],
                reward=float(self.reward[i]), next_state=self.next_state[i], done=bool(self.done[i]),
                policy_version=int(self.policy_version[i]), e_t=float(self.e_t[i]), f_t=float(self.f_t[i]),
                advanced=bool(self.advanced[i])))
        return out


TransitionData = Transition | TransitionBatch
"""What a ``transitions/<source>/<worker>`` key carries: one transition or a batch of them."""
Kind = type[Message] | UnionType
"""What a receiver expects on a key: one message class, or a union of them (`TransitionData`)."""


def transition_rows(msg: Transition | TransitionBatch) -> list[Transition]:
    """The transitions of either kind of message on a transitions key."""
    return msg.rows() if isinstance(msg, TransitionBatch) else [msg]


def content_ids(msg: TransitionData) -> list[int]:
    """A 64-bit identity per transition of ``msg`` from what it says, not when it was sent: its episode
    id, step, state, action (p_g, δ, p_p) and reward, without ``seq`` or ``t``. The same transition
    sent again by a restarted worker (a demonstration worker replaying its seeds) has the same one."""
    fields = ("episode", "step", "state", "delta", "p_p", "p_g", "reward")
    rows = ([tuple(getattr(msg, f) for f in fields)] if isinstance(msg, Transition)
            else zip(*(getattr(msg, f) for f in fields)))
    out = []
    for ep, step, state, delta, p_p, p_g, reward in rows:
        h = hashlib.blake2b(f"{ep}/{int(step)}/".encode(), digest_size=8)
        for a in (state, delta, p_p):
            h.update(np.ascontiguousarray(a, F32).tobytes())
        h.update(f"{int(p_g)}/{float(reward)!r}".encode())
        out.append(int.from_bytes(h.digest(), "little"))
    return out


def seq_span(msg: Message) -> int:
    """How many ``seq`` numbers a message uses: its rows for a batch, else 1."""
    return len(msg.episode) if isinstance(msg, TransitionBatch) else 1


class _Span(msgspec.Struct):
    kind: str = ""
    seq: int = -1
    t: int = 0
    episode: Any = None


_span_decoder = msgspec.msgpack.Decoder(_Span)


def _span(payload: bytes) -> _Span | None:
    try:
        msg = _span_decoder.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None
    return msg if msg.seq >= 0 and msg.kind else None


def _seq_t_n(msg: _Span) -> tuple[int, int, int]:
    return msg.seq, msg.t, len(msg.episode) if msg.kind == "transitions" and isinstance(msg.episode, list) else 1


def message_span(payload: bytes) -> tuple[int, int, int] | None:
    """``(seq, t, n)`` of any message's payload without decoding the rest of it (a batch's arrays
    above all): the recorder counts and deduplicates with it. ``n`` is a batch's rows, else 1; None
    when the payload is not a stamped message."""
    msg = _span(payload)
    return None if msg is None else _seq_t_n(msg)


def transition_span(payload: bytes) -> tuple[int, int, int] | None:
    """`message_span` of a transition or a batch of them; None for any other payload."""
    msg = _span(payload)
    return _seq_t_n(msg) if msg is not None and msg.kind in ("transition", "transitions") else None


def count_transitions(payload: bytes) -> int:
    """Transitions in a payload of a transitions key without decoding its arrays; 0 when it is not one."""
    span = transition_span(payload)
    return 0 if span is None else span[2]


class Episode(Message, tag="episode"):
    """Summary of a finished episode, put once on ``episodes/<source>/<worker>``."""

    task: str
    mode: str
    episode: str
    steps: int
    ret: float
    success: bool
    e_t: float
    f_t: float
    policy_version: int
    test: bool = False
    seed: int = -1
    """The env seed the episode started from (``reset(seed=...)``), so it can be replayed; −1 when
    the start was not seeded (and in logs written before the field existed)."""

    FINITE = ("ret", "e_t", "f_t")
    NAMES = ("task", "mode", "episode")

    @classmethod
    def of(cls, record: EpisodeRecord) -> Episode:
        """The message of an episode record."""
        return cls(**{name: getattr(record, name) for name in _EPISODE_FIELDS})

    def record(self) -> EpisodeRecord:
        """The episode this message carries, as the domain keeps it."""
        return EpisodeRecord(**{name: getattr(self, name) for name in _EPISODE_FIELDS})

    def check(self) -> None:
        _check_task(self.task)
        if self.mode not in ("simple", "challenging"):
            raise ValueError(f"field `mode` = {self.mode!r} is not 'simple' or 'challenging'")
        _check_range("steps", self.steps, 0)
        _check_range("policy_version", self.policy_version, POLICY_SCRIPTED)
        _check_range("seed", self.seed, -1)


_EPISODE_FIELDS = tuple(EpisodeRecord.__dataclass_fields__)


class Evaluation(Message, tag="evaluation"):
    """One policy's figures over a fixed set of starts (the held-out ones: `common.tasks.starts`), put
    once per evaluation on ``evaluations/<worker>``: mean total reward ± standard error and the paper's
    physical-experiment figures (final completion, success = completion > 0.9, shares ≥ 0.6 / ≥ 0.8,
    average actions). ``label`` says which policy: ``pretrained`` (the learner's at the end of its
    pre-training) or ``latest`` (the newest weights when the evaluation began)."""

    task: str
    mode: str
    engine: str
    label: Literal["pretrained", "latest"]
    policy_version: int
    updates: int
    """Learner updates behind the evaluated weights (−1: not known)."""
    split: str
    seed: int
    """The first start's seed; the starts are ``seed`` … ``seed + episodes − 1``."""
    episodes: int
    mean: float
    sem: float
    success_rate: float
    completion_mean: float
    completion_ge_06: float
    completion_ge_08: float
    steps_mean: float
    seconds: float

    FINITE = ("mean", "sem", "success_rate", "completion_mean", "completion_ge_06", "completion_ge_08", "steps_mean",
              "seconds")
    NAMES = ("task", "mode", "engine", "split")

    def check(self) -> None:
        _check_task(self.task)
        _check_range("policy_version", self.policy_version, 0)
        _check_range("updates", self.updates, -1)
        _check_range("seed", self.seed, 0)
        _check_range("episodes", self.episodes, 1)
        for name in ("success_rate", "completion_mean", "completion_ge_06", "completion_ge_08"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"field `{name}` = {getattr(self, name)} is not a share in [0, 1]")


def _check_tensors(name: str, tensors: dict[str, np.ndarray]) -> None:
    for key, value in tensors.items():
        _check_str(f"{name}.{key}", key)
        if not isinstance(value, np.ndarray) or value.dtype.kind != "f":
            raise ValueError(f"field `{name}.{key}` must be a float array")
        if not _all_finite(value):
            raise ValueError(f"field `{name}.{key}` holds NaN or inf")


class Weights(Message, tag="weights", omit_defaults=True):
    """Versioned policy weights: actor μ and grasp-point selector H as name → array maps, and what it
    takes to rebuild the policy from them (network shape, exploration noise, action scale).

    Fields at their default are left off the wire, so a receiver from before a field was added reads
    a message that does not use it, and refuses by the field's name one that does (a leaky μ read
    as a ReLU one would act otherwise without a word)."""

    version: int
    algo: str
    """The algorithm's code, "1"–"8" (common/algo/variants.py)."""
    task: str
    actor: dict[str, np.ndarray]
    selector: dict[str, np.ndarray]
    meta: dict[str, str] = {}
    """Free-form information for people (not read by any receiver)."""
    depth: int | None = None
    """Hidden layers of μ (and of the neural grasp head). Required from v2, like the fields below."""
    width: int | None = None
    negative_slope: float | None = None
    """The hidden layers' activation: None is ReLU (as every message before this field; a 0 is made
    None, to stay off the wire), else a leaky ReLU of this negative slope (`HGCRConfig.negative_slope`)."""
    explore_sigma: float | None = None
    """σ of the exploration noise, in normalised action units."""
    grasp_epsilon: float | None = None
    """While exploring, the chance of grasping a uniformly drawn endpoint instead of H's
    (`HGCRConfig.grasp_epsilon`): None is 0 (as every message before this field; a 0 is made None)."""
    delta_max: float | None = None
    """The action scale the policy was trained with: |δ_i| ≤ delta_max, p_p within [p_p_low, p_p_high]."""
    p_p_low: np.ndarray | None = None
    p_p_high: np.ndarray | None = None
    updates: int | None = None
    """Learner updates behind these weights."""
    placement_frame: str = "base"
    """The frame μ's p_p is in ("base" or "grasp", `ActionScale`); receivers act in the base frame."""

    NAMES = ("algo", "task")
    POLICY_FIELDS: ClassVar[tuple[str, ...]] = (
        "depth", "width", "explore_sigma", "delta_max", "p_p_low", "p_p_high", "updates")

    def check(self) -> None:
        _check_task(self.task)
        _check_range("version", self.version, 0)
        _check_tensors("actor", self.actor)
        _check_tensors("selector", self.selector)
        if self.v < 2:  # the v1 defaults and meta strings, as v1 actors read them
            scale = ActionScale.default()
            self.depth = int(self.meta.get("depth", 50)) if self.depth is None else self.depth
            self.width = int(self.meta.get("width", 16)) if self.width is None else self.width
            if self.explore_sigma is None:
                self.explore_sigma = float(self.meta.get("explore_sigma", 0.1))
            self.delta_max = scale.delta_max if self.delta_max is None else self.delta_max
            self.p_p_low = scale.p_p_low.astype(F32) if self.p_p_low is None else self.p_p_low
            self.p_p_high = scale.p_p_high.astype(F32) if self.p_p_high is None else self.p_p_high
            self.updates = int(self.meta.get("updates", 0)) if self.updates is None else self.updates
        missing = [name for name in self.POLICY_FIELDS if getattr(self, name) is None]
        if missing:
            raise ValueError(f"field `{missing[0]}` is required (schema v2)")
        assert (self.depth is not None and self.width is not None and self.updates is not None
                and self.explore_sigma is not None and self.delta_max is not None
                and self.p_p_low is not None and self.p_p_high is not None)  # `missing` is empty
        _check_range("depth", self.depth, 1, 1000)
        _check_range("width", self.width, 1, 100_000)
        _check_range("updates", self.updates, 0)
        _check_finite("explore_sigma", self.explore_sigma)
        if self.grasp_epsilon is not None:
            _check_finite("grasp_epsilon", self.grasp_epsilon)
            _check_range("grasp_epsilon", self.grasp_epsilon, 0, 1)
            if self.grasp_epsilon == 0.0:
                self.grasp_epsilon = None
        if self.negative_slope is not None:
            _check_finite("negative_slope", self.negative_slope)
            if not 0.0 <= self.negative_slope < 1.0:
                raise ValueError(f"field `negative_slope` must be in [0, 1), got {self.negative_slope}")
            if self.negative_slope == 0.0:
                self.negative_slope = None
        _check_finite("delta_max", self.delta_max)
        if self.explore_sigma < 0 or self.delta_max <= 0:
            raise ValueError("fields `explore_sigma` must be ≥ 0 and `delta_max` > 0")
        for name in ("p_p_low", "p_p_high"):
            _check_array(name, getattr(self, name), ArraySpec(F32, (3,)))
        if not (self.p_p_low < self.p_p_high).all():
            raise ValueError("field `p_p_low` must lie below `p_p_high` on every axis")
        if self.placement_frame not in PLACEMENT_FRAMES:
            raise ValueError(f"field `placement_frame` must be one of {PLACEMENT_FRAMES}, "
                             f"got {self.placement_frame!r}")

    def action_scale(self) -> ActionScale:
        """The scale of a checked message (`check` fills and requires its fields)."""
        if self.delta_max is None or self.p_p_low is None or self.p_p_high is None:
            raise ValueError("weights without their action scale: check() the message first")
        return ActionScale(self.delta_max, self.p_p_low, self.p_p_high, self.placement_frame,
                           TASKS[self.task].endpoints)


class Metrics(Message, tag="metrics"):
    """Counters and rates of one service instance."""

    service: str
    worker: str = msgspec.field(name="id")
    """The instance's worker id (``id`` on the wire)."""
    values: dict[str, float]

    NAMES = ("service", "worker")

    def check(self) -> None:
        for key, value in self.values.items():
            _check_str(f"values.{key}", key)
            _check_finite(f"values.{key}", value)


class RunConfig(Message, tag="config"):
    """The settings a process runs with, each value as JSON text (the recorder keeps them as MCAP metadata)."""

    service: str
    worker: str
    values: dict[str, str]

    NAMES = ("service", "worker")

    def check(self) -> None:
        for key, value in self.values.items():
            _check_str(f"values.{key}", key)
            _check_str(f"values.{key}", value, limit=65536, empty=True)


class Ack(Message, tag="ack"):
    """The learner's credit to one sender: every transition up to ``ingested`` is in its buffers."""

    receiver: str
    ingested: int

    NAMES = ("receiver",)

    def check(self) -> None:
        _check_range("ingested", self.ingested, -1)


class CameraFrame(Message, tag="camera_frame"):
    """One encoded image: colour as JPEG/PNG, depth as 16-bit PNG in units of ``depth_scale`` metres."""

    cam: str
    stream: Literal["color", "depth"]
    format: Literal["jpeg", "png"]
    width: int
    height: int
    data: bytes
    depth_scale: float = 0.001

    FINITE = ("depth_scale",)
    NAMES = ("cam",)

    def check(self) -> None:
        _check_range("width", self.width, 1, 8192)
        _check_range("height", self.height, 1, 8192)
        if not self.data:
            raise ValueError("field `data` must not be empty")
        if self.depth_scale <= 0:
            raise ValueError("field `depth_scale` must be positive")


class CameraInfo(Message, tag="camera_info"):
    """Pinhole intrinsics K, distortion D and the camera pose T_base_cam in the robot base frame."""

    cam: str
    width: int
    height: int
    K: np.ndarray
    D: np.ndarray
    T_base_cam: np.ndarray

    ARRAYS = {
        "K": ArraySpec(F64, (3, 3)),
        "D": ArraySpec(F64, (None,)),
        "T_base_cam": ArraySpec(F64, (4, 4)),
    }
    NAMES = ("cam",)

    def check(self) -> None:
        _check_range("width", self.width, 1, 8192)
        _check_range("height", self.height, 1, 8192)


class PerceptionState(Message, tag="perception_state"):
    """State s_t measured from a camera frame, with the endpoints it came from."""

    cam: str
    task: str
    frame_seq: int
    state: np.ndarray
    endpoints: np.ndarray
    f_t: float
    placed: int = -1
    """Id of the last robot command whose placement this state includes (taken from a frame after its
    result): a robot actor waits for the state of its own command."""
    reasons: list[str] = []
    """Why this state cannot be the cloth's (`common.perception.gates`); empty when it passed every gate.
    Nothing acts on a state with reasons: the robot actor holds and says them. A frame with no cloth
    to measure goes out with zeros and the reason "no cloth: …"."""
    quality: float = 1.0
    """How well the state is supported, in [0, 1]: the smallest share of the cloth's pixels around an
    endpoint with a depth return (`common.perception.state.Perceived.quality`); 0 with reasons."""

    ARRAYS = {"state": ArraySpec(F32, (None,)), "endpoints": ArraySpec(F32, (None, 3))}
    FINITE = ("f_t", "quality")
    NAMES = ("cam", "task")

    def check(self) -> None:
        dim = _check_task(self.task)
        if self.state.shape[0] != dim:
            raise ValueError(f"field `state` must have {dim} entries for task {self.task!r}")
        if self.endpoints.shape[0] != TASKS[self.task].endpoints:
            raise ValueError(f"field `endpoints` must have {TASKS[self.task].endpoints} rows")
        _check_range("frame_seq", self.frame_seq, 0)
        if len(self.reasons) > 32:
            raise ValueError(f"field `reasons` holds {len(self.reasons)} entries, at most 32")
        if not 0.0 <= self.quality <= 1.0:
            raise ValueError(f"field `quality` = {self.quality} is outside [0, 1]")
        for r in self.reasons:
            _check_str("reasons", r, limit=1000)


class RobotCommand(Message, tag="robot_command"):
    """Execute a_t: grasp at g_t = p_{p_g} + δ, place at p_p (robot base frame, metres)."""

    robot: str
    command_id: int
    task: str
    p_g: int
    delta: np.ndarray
    g_t: np.ndarray
    p_p: np.ndarray
    policy_version: int
    speed: float | None = None
    """Tool speed (m/s) for this action; None: the gateway's default. Above the gateway's cap it is refused."""
    acceleration: float | None = None
    holder: str = ""
    """The commander that sent it: the gateway runs it only while this holder has the robot's lease
    (`common.robot.lease`)."""

    ARRAYS = {
        "delta": ArraySpec(F32, (3,)),
        "g_t": ArraySpec(F32, (3,)),
        "p_p": ArraySpec(F32, (3,)),
    }
    NAMES = ("robot", "task")

    def check(self) -> None:
        _check_task(self.task)
        _check_range("command_id", self.command_id, 0)
        _check_range("p_g", self.p_g, 0, TASKS[self.task].endpoints - 1)
        _check_range("policy_version", self.policy_version, POLICY_SCRIPTED)
        _check_str("holder", self.holder, limit=200, empty=True)


class RobotMove(Message, tag="robot_move"):
    """Move the tool to ``pose`` = (x, y, z, rx, ry, rz), metres and axis-angle, robot base frame (the
    poses of a calibration); checked like a command, answered on ``result``."""

    robot: str
    command_id: int
    pose: np.ndarray
    speed: float | None = None
    acceleration: float | None = None
    holder: str = ""
    """As `RobotCommand.holder`."""

    ARRAYS = {"pose": ArraySpec(F64, (6,))}
    NAMES = ("robot",)

    def check(self) -> None:
        _check_range("command_id", self.command_id, 0)
        _check_str("holder", self.holder, limit=200, empty=True)


class RobotResult(Message, tag="robot_result"):
    """Outcome of one RobotCommand."""

    robot: str
    command_id: int
    ok: bool
    duration_s: float
    error: str = ""
    refused: bool = False
    """True: the command was refused before anything moved (the error says why), so it made no
    transition; False with an error: it started and was stopped or failed."""

    FINITE = ("duration_s",)
    NAMES = ("robot",)

    def check(self) -> None:
        _check_range("command_id", self.command_id, 0)
        _check_str("error", self.error, limit=4096, empty=True)


class RobotState(Message, tag="robot_state"):
    """Joint positions q (rad), tool pose (x, y, z, qx, qy, qz, qw) and gripper opening (m)."""

    robot: str
    q: np.ndarray
    tcp: np.ndarray
    gripper: float
    moving: bool

    ARRAYS = {"q": ArraySpec(F64, (6,)), "tcp": ArraySpec(F64, (7,))}
    FINITE = ("gripper",)
    NAMES = ("robot",)


class RobotStop(Message, tag="robot_stop"):
    """Halt the robot now: the gateway ends the running move, drops what was pending and latches,
    refusing every command until the lease holder resumes (``robot/<robot>/resume``). Anyone the bus
    lets put it may send it."""

    robot: str
    reason: str = ""

    NAMES = ("robot",)

    def check(self) -> None:
        _check_str("reason", self.reason, limit=4096, empty=True)


KINDS: tuple[type[Message], ...] = (
    Transition, TransitionBatch, Episode, Evaluation, Weights, Metrics, RunConfig, Ack, CameraFrame, CameraInfo, PerceptionState,
    RobotCommand, RobotMove, RobotResult, RobotState, RobotStop,
)
AnyMessage = (
    Transition | TransitionBatch | Episode | Evaluation | Weights | Metrics | RunConfig | Ack | CameraFrame
    | CameraInfo | PerceptionState | RobotCommand | RobotMove | RobotResult | RobotState | RobotStop
)

# --- codec ---------------------------------------------------------------------------------------

_encoder = msgspec.msgpack.Encoder(enc_hook=_enc_hook)
_any_decoder = msgspec.msgpack.Decoder(AnyMessage, dec_hook=_dec_hook)
_decoders: dict[Any, msgspec.msgpack.Decoder] = {k: msgspec.msgpack.Decoder(k, dec_hook=_dec_hook) for k in KINDS}
_decoders[TransitionData] = msgspec.msgpack.Decoder(TransitionData, dec_hook=_dec_hook)


def encode(msg: Message) -> bytes:
    """The msgpack bytes of ``msg`` (validated when it was built)."""
    return _encoder.encode(msg)


def decode(payload: bytes | bytearray | memoryview, kind: Kind | None = None) -> Any:
    """Parse and validate ``payload``; with ``kind`` it must be that kind.

    Raises `MessageError` (and nothing else) for anything that is not a valid message.
    """
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise MessageError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    decoder = _any_decoder if kind is None else _decoders[kind]
    try:
        return decoder.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError, ValueError, TypeError, OverflowError) as e:
        raise MessageError(_describe(e, payload)) from None
    except RecursionError:
        raise MessageError("payload is nested too deeply") from None


def _describe(e: Exception, payload: Any) -> str:
    text = str(e)
    if isinstance(e, msgspec.DecodeError) and not isinstance(e, msgspec.ValidationError):
        return f"not a valid msgpack message: {text}"
    if "`$.v`" in text:
        return f"unsupported schema version (this side speaks v{SCHEMA_VERSION}): {text}"
    return text


def kind_name(kind: Kind) -> str:
    """The ``kind`` tag of a message class, e.g. ``"transition"``."""
    if kind is TransitionData:  # a transitions key's channel: named as before batches existed
        return "transition"
    assert isinstance(kind, type), f"{kind} is not a message class"
    return kind.__struct_config__.tag  # type: ignore[return-value]


def json_schema(kind: Kind) -> dict[str, Any]:
    """JSON schema of a kind (arrays described as their wire map), for MCAP channels and Foxglove."""

    def hook(tp: type) -> dict[str, Any]:
        if tp is np.ndarray:
            return {
                "type": "object",
                "properties": {
                    "dtype": {"type": "string"},
                    "shape": {"type": "array", "items": {"type": "integer"}},
                    "data": {"type": "string", "contentEncoding": "base64"},
                },
                "required": ["dtype", "shape", "data"],
            }
        raise NotImplementedError  # msgspec's "no schema for this type"

    return msgspec.json.schema(kind, schema_hook=hook)


_FAMILY_KINDS: dict[str, Any] = {
    "transitions": TransitionData,
    "episodes": Episode,
    "evaluations": Evaluation,
    "weights": Weights,
    "metrics": Metrics,
    "config": RunConfig,
    "acks": Ack,
    "perception": PerceptionState,
}
_ROBOT_KINDS: dict[str, type[Message]] = {
    "command": RobotCommand, "move": RobotMove, "result": RobotResult, "state": RobotState, "stop": RobotStop,
}


def kind_for_key(key: str) -> type[Message] | None:
    """The message kind that travels on a concrete key of the key space, or None if it has none."""
    from common.bus.keys import parse

    try:
        k = parse(key)
    except ValueError:
        return None
    if k.family == "camera" and k.parts:
        return CameraInfo if k.parts[-1] == "info" else CameraFrame
    if k.family == "robot" and k.parts:
        return _ROBOT_KINDS.get(k.parts[-1])
    return _FAMILY_KINDS.get(k.family)
