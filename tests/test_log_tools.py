"""`hgcr log export --foxglove`: JSON channels with jsonschema, camera frames as CompressedImage."""

from __future__ import annotations

import base64
import json
import subprocess

import cv2
import numpy as np
from conftest import PYTHON, REPO
from mcap.reader import make_reader

from common.bus import keys
from common.bus.messages import CameraFrame, Transition, encode
from common.mcaplog.writer import LogWriter


def test_export_foxglove(tmp_path):
    src, dst = tmp_path / "run.mcap", tmp_path / "foxglove.mcap"
    ok, png = cv2.imencode(".png", np.full((8, 8, 3), 200, np.uint8))
    s = np.arange(13, dtype=np.float32)
    tr = Transition(task="diagonal-fold", episode="e0", step=0, state=s, p_g=1, delta=np.zeros(3, np.float32),
                    p_p=np.ones(3, np.float32), reward=3.0, next_state=s, done=False, policy_version=2,
                    e_t=0.2, f_t=0.9, advanced=True)
    frame = CameraFrame(cam="top", stream="color", format="png", width=8, height=8, data=png.tobytes())
    with LogWriter(src, metadata={"run": {"run": "x"}}) as w:
        w.write(keys.transitions("x", "actor", "a"), encode(tr))
        w.write(keys.camera("x", "top", "color"), encode(frame))
        w.write(keys.transitions("x", "actor", "a"), b"\x00broken")
    out = subprocess.run([PYTHON, "-m", "services.cli", "log", "export", str(src), "--foxglove", str(dst), "--json"],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["messages"] == 2 and result["skipped"] == 1
    with open(dst, "rb") as f:
        got = {channel.topic: (schema, channel, json.loads(message.data))
               for schema, channel, message in make_reader(f).iter_messages()}
    schema, channel, body = got[keys.transitions("x", "actor", "a")]
    assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
    assert body["state"] == s.tolist() and body["p_g"] == 1 and body["kind"] == "transition"
    assert json.loads(schema.data)["properties"]["state"]["type"] == "array"
    schema, channel, body = got[keys.camera("x", "top", "color")]
    assert schema.name == "foxglove.CompressedImage" and body["format"] == "png" and body["frame_id"] == "top"
    assert base64.b64decode(body["data"]) == png.tobytes()
