"""Key space and session configuration."""

from __future__ import annotations

import json

import pytest
import zenoh

from common.bus import keys
from common.bus.config import DEFAULT_ENDPOINT, BusSettings
from common.bus.messages import CameraInfo, RobotCommand, TransitionData, Weights, kind_for_key


def test_keys_follow_the_design():
    assert keys.transitions("r1", "actor", "3") == "hgcr/r1/transitions/actor/3"
    assert keys.episodes("r1", "demo", "nmpc-0") == "hgcr/r1/episodes/demo/nmpc-0"
    assert keys.weights_latest("r1") == "hgcr/r1/weights/latest"
    assert keys.camera("r1", "d435", "depth") == "hgcr/r1/camera/d435/depth"
    assert keys.robot("r1", "ur5e", "command") == "hgcr/r1/robot/ur5e/command"
    assert keys.worker_token("r1", "actor", "0") == "hgcr/r1/workers/actor/0"
    # every function yields a valid Zenoh key expression, and the `_all` forms cover the keys
    assert zenoh.KeyExpr(keys.transitions_all("r1")).includes(zenoh.KeyExpr(keys.transitions("r1", "robot", "a")))
    assert zenoh.KeyExpr(keys.run_all("r1")).includes(zenoh.KeyExpr(keys.weights("r1")))
    assert not zenoh.KeyExpr(keys.run_all("r2")).intersects(zenoh.KeyExpr(keys.weights("r1")))


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "a b", "x$"])
def test_bad_names_are_refused(bad):
    with pytest.raises(ValueError):
        keys.transitions("run", "actor", bad)
    with pytest.raises(ValueError):
        keys.run_all(bad)


def test_unknown_source_is_refused():
    with pytest.raises(ValueError, match="source"):
        keys.transitions("run", "human", "0")


def test_kind_for_key():
    assert kind_for_key(keys.transitions("r", "demo", "0")) is TransitionData  # one, or a batch
    assert kind_for_key(keys.weights_latest("r")) is Weights
    assert kind_for_key(keys.camera("r", "c", "info")) is CameraInfo
    assert kind_for_key(keys.robot("r", "u", "command")) is RobotCommand
    assert kind_for_key("not/ours") is None


def conf_json(settings: BusSettings, path: str):
    return json.loads(settings.zenoh_config().get_json(path))


def test_default_is_a_loopback_client_without_multicast(monkeypatch):
    for var in ("ZENOH_CONFIG", "ZENOH_CONNECT", "ZENOH_LISTEN", "ZENOH_MODE"):
        monkeypatch.delenv(var, raising=False)
    s = BusSettings.from_env()
    assert conf_json(s, "mode") == "client"
    assert conf_json(s, "connect/endpoints") == [DEFAULT_ENDPOINT]
    assert conf_json(s, "scouting/multicast/enabled") is False


def test_environment_overrides(monkeypatch):
    monkeypatch.setenv("ZENOH_CONNECT", "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447")
    monkeypatch.setenv("ZENOH_LISTEN", "tcp/127.0.0.1:7500")
    monkeypatch.setenv("ZENOH_MODE", "peer")
    s = BusSettings.from_env()
    assert conf_json(s, "mode") == "peer"
    assert conf_json(s, "connect/endpoints") == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]
    assert conf_json(s, "listen/endpoints") == ["tcp/127.0.0.1:7500"]


def test_config_file_is_the_base(tmp_path, monkeypatch):
    f = tmp_path / "zenoh.json5"
    f.write_text('{ mode: "peer", connect: { endpoints: ["tcp/127.0.0.1:9999"] }, // comment\n }')
    monkeypatch.setenv("ZENOH_CONFIG", str(f))
    monkeypatch.delenv("ZENOH_CONNECT", raising=False)
    monkeypatch.delenv("ZENOH_MODE", raising=False)
    s = BusSettings.from_env()
    assert conf_json(s, "mode") == "peer"
    assert conf_json(s, "connect/endpoints") == ["tcp/127.0.0.1:9999"]


def test_missing_config_file_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.json5"):
        BusSettings(config=tmp_path / "nope.json5").zenoh_config()


def test_a_default_worker_id_counts_its_starts_and_a_chosen_one_stays_at_zero(tmp_path, monkeypatch):
    """A container restarted in place keeps its host name (so its pid-1 worker id) and its files: the
    count of starts there is what moves its seeds on (`episode_stem`) instead of replaying them."""
    from common.workers import default_incarnation, default_worker, episode_stem, starts_before

    assert [starts_before("abc123-1", tmp_path) for _ in range(3)] == [0, 1, 2]
    assert starts_before("other-1", tmp_path) == 0
    monkeypatch.setenv("TMPDIR", str(tmp_path / "tmp"))
    import tempfile
    monkeypatch.setattr(tempfile, "tempdir", None)
    assert [default_incarnation(default_worker()) for _ in range(2)] == [0, 1]
    assert default_incarnation("a-named-worker") == 0
    assert episode_stem(default_worker(), 1) == f"{default_worker()}.r1"
