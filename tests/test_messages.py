"""Every message kind round-trips exactly; every invalid payload gives MessageError naming the problem."""

from __future__ import annotations

import math
import random
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.bus import messages as m
from common.tasks import TASKS

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
f32 = st.floats(allow_nan=False, allow_infinity=False, width=32)
name = st.text(alphabet=st.characters(codec="utf-8", exclude_categories=["Cs"]), min_size=1, max_size=40)
u32 = st.integers(0, 2**32)


def arr(shape, dtype=np.float32, elements=f32):
    return st.lists(elements, min_size=math.prod(shape), max_size=math.prod(shape)).map(
        lambda xs: np.array(xs, dtype=dtype).reshape(shape)
    )


header = dict(seq=st.integers(0, 2**62), t=st.integers(0, 2**63 - 1))


@st.composite
def transitions(draw):
    task = draw(st.sampled_from(sorted(TASKS)))
    spec = TASKS[task]
    return m.Transition(
        task=task, episode=draw(name), step=draw(u32), state=draw(arr((spec.state_dim,))),
        p_g=draw(st.integers(0, spec.endpoints - 1)), delta=draw(arr((3,))), p_p=draw(arr((3,))),
        reward=draw(finite), next_state=draw(arr((spec.state_dim,))), done=draw(st.booleans()),
        policy_version=draw(st.integers(-1, 2**40)), e_t=draw(finite), f_t=draw(finite), advanced=draw(st.booleans()),
        seq=draw(header["seq"]), t=draw(header["t"]),
    )


@st.composite
def transition_batches(draw):
    first = draw(transitions())
    more = [t for t in draw(st.lists(transitions(), max_size=3)) if t.task == first.task]
    b = m.TransitionBatch.of([first] + more)
    b.seq, b.t = draw(header["seq"]), draw(header["t"])
    return b


@st.composite
def episodes(draw):
    return m.Episode(task=draw(st.sampled_from(sorted(TASKS))), mode=draw(st.sampled_from(["simple", "challenging"])),
                     episode=draw(name), steps=draw(u32), ret=draw(finite), success=draw(st.booleans()),
                     e_t=draw(finite), f_t=draw(finite), policy_version=draw(st.integers(-1, 10**9)),
                     test=draw(st.booleans()), seed=draw(st.integers(-1, 2**40)), seq=draw(header["seq"]))


share = st.floats(0.0, 1.0)


@st.composite
def evaluations(draw):
    return m.Evaluation(task=draw(st.sampled_from(sorted(TASKS))), mode=draw(st.sampled_from(["simple", "challenging"])),
                        engine=draw(st.sampled_from(["pybullet", "mujoco"])),
                        label=draw(st.sampled_from(["pretrained", "latest"])), policy_version=draw(u32),
                        updates=draw(st.integers(-1, 2**40)), split="heldout", seed=draw(st.integers(0, 2**40)),
                        episodes=draw(st.integers(1, 1000)), mean=draw(finite), sem=draw(finite),
                        success_rate=draw(share), completion_mean=draw(share), completion_ge_06=draw(share),
                        completion_ge_08=draw(share), steps_mean=draw(finite), seconds=draw(finite))


tensors = st.dictionaries(name, st.integers(0, 5).flatmap(lambda n: arr((n, 2))), max_size=4)


@st.composite
def weights(draw):
    return m.Weights(version=draw(st.integers(0, 2**40)), algo=draw(name), task=draw(st.sampled_from(sorted(TASKS))),
                     actor=draw(tensors), selector=draw(tensors),
                     meta=draw(st.dictionaries(name, st.text(max_size=20), max_size=3)),
                     depth=draw(st.integers(1, 100)), width=draw(st.integers(1, 64)),
                     explore_sigma=draw(st.floats(0, 1)), delta_max=0.06, p_p_low=np.zeros(3, np.float32),
                     p_p_high=np.ones(3, np.float32), updates=draw(st.integers(0, 2**40)))


@st.composite
def metrics(draw):
    return m.Metrics(service=draw(name), worker=draw(name), values=draw(st.dictionaries(name, finite, max_size=6)))


@st.composite
def camera_frames(draw):
    return m.CameraFrame(cam=draw(name), stream=draw(st.sampled_from(["color", "depth"])),
                         format=draw(st.sampled_from(["jpeg", "png"])), width=draw(st.integers(1, 8192)),
                         height=draw(st.integers(1, 8192)), data=draw(st.binary(min_size=1, max_size=64)),
                         depth_scale=draw(st.floats(1e-6, 1.0)))


@st.composite
def camera_infos(draw):
    return m.CameraInfo(cam=draw(name), width=draw(st.integers(1, 8192)), height=draw(st.integers(1, 8192)),
                        K=draw(arr((3, 3), np.float64, finite)), D=draw(st.integers(0, 8).flatmap(lambda n: arr((n,), np.float64, finite))),
                        T_base_cam=draw(arr((4, 4), np.float64, finite)))


@st.composite
def perception_states(draw):
    task = draw(st.sampled_from(sorted(TASKS)))
    spec = TASKS[task]
    return m.PerceptionState(cam=draw(name), task=task, frame_seq=draw(u32), state=draw(arr((spec.state_dim,))),
                             endpoints=draw(arr((spec.endpoints, 3))), f_t=draw(finite))


@st.composite
def robot_commands(draw):
    task = draw(st.sampled_from(sorted(TASKS)))
    return m.RobotCommand(robot=draw(name), command_id=draw(u32), task=task,
                          p_g=draw(st.integers(0, TASKS[task].endpoints - 1)), delta=draw(arr((3,))),
                          g_t=draw(arr((3,))), p_p=draw(arr((3,))), policy_version=draw(st.integers(-1, 99)))


@st.composite
def robot_results(draw):
    return m.RobotResult(robot=draw(name), command_id=draw(u32), ok=draw(st.booleans()),
                         duration_s=draw(finite), error=draw(st.text(max_size=100)))


@st.composite
def robot_states(draw):
    return m.RobotState(robot=draw(name), q=draw(arr((6,), np.float64, finite)), tcp=draw(arr((7,), np.float64, finite)),
                        gripper=draw(finite), moving=draw(st.booleans()))


STRATEGIES = {
    m.Transition: transitions(), m.TransitionBatch: transition_batches(), m.Episode: episodes(), m.Weights: weights(), m.Metrics: metrics(),
    m.Evaluation: evaluations(),
    m.CameraFrame: camera_frames(), m.CameraInfo: camera_infos(), m.PerceptionState: perception_states(),
    m.RobotCommand: robot_commands(), m.RobotResult: robot_results(), m.RobotState: robot_states(),
    m.Ack: st.builds(lambda r, i: m.Ack(receiver=r, ingested=i), name, st.integers(-1, 2**40)),
    m.RobotMove: st.builds(lambda r, c, pose: m.RobotMove(robot=r, command_id=c, pose=pose), name,
                           st.integers(0, 2**40), arr((6,), np.float64)),
    m.RobotStop: st.builds(lambda r, why: m.RobotStop(robot=r, reason=why), name, st.text(max_size=40)),
    m.RunConfig: st.builds(lambda s, w, v: m.RunConfig(service=s, worker=w, values=v), name, name,
                           st.dictionaries(name, st.text(max_size=40), max_size=4)),
}


def test_every_kind_has_a_strategy():
    assert set(STRATEGIES) == set(m.KINDS)


def assert_same(a, b):
    assert type(a) is type(b)
    for f in a.__struct_fields__:
        x, y = getattr(a, f), getattr(b, f)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes(), f
        elif isinstance(x, dict) and x and isinstance(next(iter(x.values())), np.ndarray):
            assert x.keys() == y.keys(), f
            for k in x:
                assert x[k].tobytes() == y[k].tobytes() and x[k].shape == y[k].shape, (f, k)
        else:
            assert x == y, f


@pytest.mark.parametrize("kind", m.KINDS, ids=lambda k: m.kind_name(k))
def test_round_trip_is_exact(kind):
    @settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(STRATEGIES[kind])
    def check(msg):
        payload = m.encode(msg)
        assert_same(msg, m.decode(payload))
        assert_same(msg, m.decode(payload, kind))
        assert m.encode(m.decode(payload)) == payload

    check()


def sample_transition(**over):
    fields = dict(task="diagonal-fold", episode="ep", step=0, state=np.zeros(13, np.float32), p_g=1,
                  delta=np.zeros(3, np.float32), p_p=np.ones(3, np.float32), reward=3.0,
                  next_state=np.zeros(13, np.float32), done=False, policy_version=0, e_t=0.2, f_t=0.9,
                  advanced=False)
    fields.update(over)
    return m.Transition(**fields)


def test_wire_format_is_plain_msgpack_with_raw_arrays():
    wire = msgpack.unpackb(m.encode(sample_transition(seq=5, t=7)))
    assert wire["kind"] == "transition" and wire["v"] == m.SCHEMA_VERSION
    assert wire["seq"] == 5 and wire["t"] == 7
    assert wire["p_p"] == {"dtype": "<f4", "shape": [3], "data": np.ones(3, np.float32).tobytes()}


def payload_of(**over):
    wire = msgpack.unpackb(m.encode(sample_transition()))
    wire.update(over)
    return msgpack.packb(wire)


@pytest.mark.parametrize("payload, words", [
    (b"\xc1\x00", "msgpack"),
    (payload_of(v=3), "schema version"),
    (payload_of(kind="nonsense"), "kind"),
    (payload_of(reward=float("nan")), "reward"),
    (payload_of(e_t=float("inf")), "e_t"),
    (payload_of(step="3"), "step"),
    (payload_of(p_g=7), "p_g"),
    (payload_of(task="iron"), "task"),
    (payload_of(extra=1), "extra"),
    (payload_of(state={"dtype": "<f4", "shape": [12], "data": b"\0" * 48}), "state"),
    (payload_of(delta={"dtype": "<f8", "shape": [3], "data": b"\0" * 24}), "delta"),
    (payload_of(delta={"dtype": "<f4", "shape": [3], "data": b"\0" * 11}), "delta"),
    (payload_of(delta={"dtype": "O", "shape": [3], "data": b"\0" * 24}), "delta"),
    (payload_of(p_p={"dtype": "<f4", "shape": [3], "data": np.array([0, np.nan, 0], np.float32).tobytes()}), "p_p"),
])
def test_invalid_payloads_name_the_problem(payload, words):
    with pytest.raises(m.MessageError, match=words):
        m.decode(payload)


def test_missing_field_is_named():
    wire = msgpack.unpackb(m.encode(sample_transition()))
    del wire["next_state"]
    with pytest.raises(m.MessageError, match="next_state"):
        m.decode(msgpack.packb(wire))


def test_oversize_payload_is_rejected_before_parsing():
    with pytest.raises(m.MessageError, match="exceeds"):
        m.decode(b"\x00" * (m.MAX_PAYLOAD_BYTES + 1))


def test_wrong_kind_for_decoder_is_rejected():
    payload = m.encode(sample_transition())
    with pytest.raises(m.MessageError):
        m.decode(payload, m.Episode)


def test_building_an_invalid_message_fails_like_decoding_it():
    with pytest.raises(ValueError, match="reward"):
        sample_transition(reward=float("nan"))
    with pytest.raises(ValueError, match="state"):
        sample_transition(state=np.zeros(28, np.float32))
    with pytest.raises(ValueError, match="delta"):
        sample_transition(delta=np.zeros(3, np.float64))


z3 = np.zeros(3, np.float32)
SAMPLES = [
    sample_transition(),
    sample_transition(task="flatten", state=np.ones(28, np.float32), next_state=np.ones(28, np.float32), p_g=7),
    m.TransitionBatch.of([sample_transition(), sample_transition(step=1, done=True)]),
    m.Episode(task="axis-fold", mode="simple", episode="e", steps=4, ret=80.0, success=True, e_t=0.1,
              f_t=0.5, policy_version=3),
    m.Evaluation(task="axis-fold", mode="simple", engine="pybullet", label="pretrained", policy_version=161,
                 updates=3200, split="heldout", seed=3_000_000, episodes=50, mean=84.8, sem=4.8, success_rate=0.77,
                 completion_mean=0.91, completion_ge_06=0.9, completion_ge_08=0.83, steps_mean=3.1, seconds=150.0),
    m.Weights(version=2, algo="hgcr-ddpg", task="flatten", actor={"l0.w": np.ones((2, 3), np.float32)},
              selector={"m": np.zeros(4, np.float32)}, depth=50, width=16, explore_sigma=0.1, delta_max=0.06,
              p_p_low=np.zeros(3, np.float32), p_p_high=np.ones(3, np.float32), updates=0),
    m.RunConfig(service="learner", worker="learner-0", values={"lambda_bc": "10.0", "seed": "0"}),
    m.Metrics(service="learner", worker="0", values={"updates_per_s": 50.0}),
    m.Ack(receiver="learner-0", ingested=41),
    m.CameraFrame(cam="top", stream="color", format="jpeg", width=4, height=3, data=b"\xff\xd8jpeg"),
    m.CameraInfo(cam="top", width=640, height=480, K=np.eye(3), D=np.zeros(5), T_base_cam=np.eye(4)),
    m.PerceptionState(cam="top", task="diagonal-fold", frame_seq=9, state=np.zeros(13, np.float32),
                      endpoints=np.zeros((4, 3), np.float32), f_t=1.0),
    m.RobotCommand(robot="ur5e", command_id=1, task="flatten", p_g=3, delta=z3, g_t=z3, p_p=z3,
                   policy_version=1),
    m.RobotResult(robot="ur5e", command_id=1, ok=False, duration_s=3.2, error="protective stop"),
    m.RobotState(robot="ur5e", q=np.zeros(6), tcp=np.zeros(7), gripper=0.05, moving=False),
    m.RobotStop(robot="ur5e", reason="operator"),
    m.RobotMove(robot="ur5e", command_id=3, pose=np.array([-0.35, 0.0, 0.35, np.pi, 0.0, 0.0]), speed=0.1),
]


def test_samples_cover_every_kind():
    assert {type(x) for x in SAMPLES} == set(m.KINDS)


def _mutations(rng: random.Random, good: list[bytes]):
    """Random bytes, bit flips, truncations, splices and structurally plausible nonsense."""
    junk_values: list[Any] = [None, True, -1, 2**64 - 1, -(2**63), 1.5, float("nan"), float("inf"), "", "x" * 300,
                   b"", b"\xff" * 9, [], [1, 2], {}, {"dtype": "<f4", "shape": [-1], "data": b""},
                   {"dtype": "<f4", "shape": [2**40], "data": b""}, {"a": {"b": {"c": [[[]]]}}}]
    while True:
        base = rng.choice(good)
        choice = rng.randrange(7)
        if choice == 0:
            yield bytes(rng.getrandbits(8) for _ in range(rng.randrange(0, 64)))
        elif choice == 1:
            b = bytearray(base)
            for _ in range(rng.randrange(1, 8)):
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            yield bytes(b)
        elif choice == 2:
            yield base[: rng.randrange(len(base))]
        elif choice == 3:
            other = rng.choice(good)
            yield base[: rng.randrange(len(base))] + other[rng.randrange(len(other)):]
        else:
            wire = msgpack.unpackb(base)
            for _ in range(rng.randrange(1, 4)):
                key = rng.choice(list(wire) + ["bogus"])
                op = rng.randrange(3)
                if op == 0 and key in wire:
                    del wire[key]
                elif op == 1 and isinstance(wire.get(key), dict):
                    sub = dict(wire[key])
                    if sub:
                        sub[rng.choice(list(sub))] = rng.choice(junk_values)
                    wire[key] = sub
                else:
                    wire[key] = rng.choice(junk_values)
            yield msgpack.packb(wire, use_bin_type=True)


@pytest.mark.parametrize("kind", [None, *m.KINDS], ids=lambda k: "any" if k is None else m.kind_name(k))
def test_fuzzed_payloads_only_raise_message_error(kind):
    rng = random.Random(1234)
    good = [m.encode(msg) for msg in SAMPLES]
    n, rejected = 10_000, 0
    for payload, _ in zip(_mutations(rng, good), range(n)):
        try:
            m.decode(payload, kind)
        except m.MessageError as e:
            assert str(e)
            rejected += 1
    assert rejected > n // 2


def test_v1_transitions_from_older_logs_get_the_tasks_advanced_rule():
    """A v1 transition has no `advanced`: the receiver applies D_grasp's rule to its states, as the
    learner did before the field existed; a v2 sender must say it."""
    from common.tasks import task_spec

    spec = task_spec("diagonal-fold")
    state = np.array([0.1, 0, 0, 0, 0.1, 0, -0.1, 0, 0, 0, -0.1, 0, 1.0], np.float32)  # e_t ≈ 0.90
    wire = msgpack.unpackb(m.encode(sample_transition(state=state, e_t=0.3, f_t=0.5, advanced=False)))
    wire["v"] = 1
    del wire["advanced"]
    old = m.decode(msgpack.packb(wire), m.Transition)
    assert old.advanced is spec.advanced(spec.error(state), 0.3, 1.0, 0.5) is True
    wire["v"] = 2
    with pytest.raises(m.MessageError, match="advanced"):
        m.decode(msgpack.packb(wire), m.Transition)


def test_episodes_of_older_logs_have_no_seed_and_a_bad_one_is_named():
    ep = m.Episode(task="axis-fold", mode="simple", episode="e", steps=4, ret=80.0, success=True, e_t=0.1,
                   f_t=0.5, policy_version=-1, seed=7)
    wire = msgpack.unpackb(m.encode(ep))
    assert m.decode(msgpack.packb(wire), m.Episode).seed == 7
    del wire["seed"]
    assert m.decode(msgpack.packb(wire), m.Episode).seed == -1
    wire["seed"] = -5
    with pytest.raises(m.MessageError, match="seed"):
        m.decode(msgpack.packb(wire), m.Episode)


def test_v1_weights_take_their_policy_fields_from_meta():
    wire = msgpack.unpackb(m.encode(next(x for x in SAMPLES if isinstance(x, m.Weights))))
    wire["v"] = 1
    for name in m.Weights.POLICY_FIELDS:
        del wire[name]
    wire["meta"] = {"depth": "4", "width": "8", "explore_sigma": "0.2"}
    old = m.decode(msgpack.packb(wire), m.Weights)
    assert (old.depth, old.width, old.explore_sigma, old.updates) == (4, 8, 0.2, 0)
    from common.tasks import ActionScale

    assert old.action_scale() == ActionScale.default()
    wire["v"] = 2
    with pytest.raises(m.MessageError, match="depth"):
        m.decode(msgpack.packb(wire), m.Weights)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(transitions(), min_size=1, max_size=6), header["seq"])
def test_a_batch_carries_its_transitions_row_by_row(trs, seq):
    """TransitionBatch.of → encode → decode → rows gives back every transition, seq counting on from the
    batch's; a transitions key decodes either kind."""
    task = trs[0].task
    trs = [t for t in trs if t.task == task]
    b = m.TransitionBatch.of(trs)
    b.seq, b.t = seq, 7
    payload = m.encode(b)
    back = m.decode(payload, m.TransitionData)
    assert isinstance(back, m.TransitionBatch) and m.seq_span(back) == len(trs) == m.count_transitions(payload)
    for i, (a, r) in enumerate(zip(trs, back.rows())):
        assert r.seq == seq + i and r.t == 7
        for field in ("task", "episode", "step", "p_g", "reward", "done", "policy_version", "e_t", "f_t", "advanced"):
            assert getattr(r, field) == getattr(a, field), field
        for field in ("state", "delta", "p_p", "next_state"):
            assert np.array_equal(getattr(r, field), getattr(a, field)), field
    single = m.encode(trs[0])
    assert m.count_transitions(single) == 1 and isinstance(m.decode(single, m.TransitionData), m.Transition)


def _batch(n=4, task="diagonal-fold"):
    tr = m.Transition(task=task, episode="e", step=0, state=np.zeros(13, np.float32), p_g=0,
                      delta=np.zeros(3, np.float32), p_p=np.zeros(3, np.float32), reward=1.0,
                      next_state=np.zeros(13, np.float32), done=False, policy_version=0, e_t=0.5, f_t=1.0, advanced=False)
    return msgpack.unpackb(m.encode(m.TransitionBatch.of([tr] * n)))


@pytest.mark.parametrize("change, names", [
    (lambda b: b.__setitem__("episode", b["episode"][:3]), "`step` has 4 rows, `episode` 3"),
    (lambda b: b["reward"].__setitem__("data", np.array([1, 2, np.nan, 4], "<f8").tobytes()), "`reward` holds NaN"),
    (lambda b: b["p_g"].__setitem__("data", np.array([0, 1, 9, 0], "<i4").tobytes()), "`p_g[2]` = 9"),
    (lambda b: b["state"].__setitem__("shape", [4, 12]), "array data holds"),
    (lambda b: b.__setitem__("episode", []), "episode (rows)"),
    (lambda b: b["state"].update(shape=[4, 12], data=b"\0" * 4 * 48), "13 columns"),
    (lambda b: b["next_state"].__setitem__("data", np.where(np.arange(52) == 30, np.inf, 0).astype("<f4").tobytes()),
     "`next_state` holds NaN or inf"),
    (lambda b: b.__setitem__("episode", ["e", "", "e", "e"]), "`episode[1]` must not be empty"),
])
def test_a_malformed_batch_is_refused_naming_the_field(change, names):
    b = _batch()
    change(b)
    with pytest.raises(m.MessageError, match=__import__("re").escape(names)):
        m.decode(msgpack.packb(b), m.TransitionData)
    assert m.count_transitions(b"\x00garbage") == 0


def test_an_evaluation_with_a_share_out_of_range_or_a_bad_label_is_refused_by_name():
    good = next(x for x in SAMPLES if isinstance(x, m.Evaluation))
    wire = msgpack.unpackb(m.encode(good))
    for field, value, words in (("success_rate", 1.5, "`success_rate` = 1.5 is not a share"),
                                ("label", "best", "label"), ("episodes", 0, "episodes"), ("mean", float("nan"), "mean")):
        with pytest.raises(m.MessageError, match=words):
            m.decode(msgpack.packb(wire | {field: value}), m.Evaluation)
