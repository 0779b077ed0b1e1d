"""Print, as one JSON line, how long the learner's weights messages took to reach this host: each
message's send time (its ``t``, stamped by the learner's sender) against its arrival here, on one
machine's clock (tests/deploy/test_two_hosts.py runs this in the worker host's namespace).

    python tests/deploy/weights_probe.py ROUTER RUN SECONDS
"""

from __future__ import annotations

import json
import statistics
import sys
import time

from common.bus import keys
from common.bus.config import BusSettings, close_session, open_session
from common.bus.messages import Weights, decode

router, run, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
lags: list[float] = []
sizes: list[int] = []
session = open_session(BusSettings(connect=[router]))


def on_sample(sample) -> None:
    payload = bytes(sample.payload.to_bytes())
    msg = decode(payload, Weights)
    lags.append((time.time_ns() - msg.t) / 1e9)
    sizes.append(len(payload))


sub = session.declare_subscriber(keys.weights(run), on_sample)
time.sleep(seconds)  # the probe's listening window
sub.undeclare()
close_session(session)
print(json.dumps({"messages": len(lags), "bytes_median": int(statistics.median(sizes)) if sizes else 0,
                  "latency_ms_median": round(1000 * statistics.median(lags), 1) if lags else None,
                  "latency_ms_p90": round(1000 * sorted(lags)[int(0.9 * (len(lags) - 1))], 1) if lags else None}))
