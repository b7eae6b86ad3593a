import json

import numpy as np
from mcap.reader import make_reader

from singer.io.foxglove import FlightLog, summarize


def _write(path):
    with FlightLog(path) as log:
        for k in range(3):
            t = 0.05 * k
            log.pose("/ep0/pose", t, [k, 0, 1], [1, 0, 0, 0])
            log.image("/ep0/camera", t, np.full((8, 12, 3), 40 * k, np.uint8))
            log.step_info("/ep0/info", t, [0.4, 0, 0, 0], distance_m=3.0 - k)


def test_flight_log_has_foxglove_channels_and_messages(tmp_path):
    path = tmp_path / "log.mcap"
    _write(path)
    info = summarize(path)
    by_topic = {c["topic"]: c for c in info["channels"]}
    assert by_topic["/ep0/pose"]["schema"] == "foxglove.PoseInFrame"
    assert by_topic["/ep0/camera"]["schema"] == "foxglove.CompressedImage"
    assert all(c["messages"] == 3 for c in info["channels"])
    with open(path, "rb") as f:
        msgs = [json.loads(m.data) for _, ch, m in make_reader(f).iter_messages(topics=["/ep0/pose"])]
    assert msgs[2]["pose"]["position"]["x"] == 2.0
    assert msgs[1]["timestamp"] == {"sec": 0, "nsec": 50_000_000}


def test_flight_log_bytes_are_deterministic(tmp_path):
    _write(tmp_path / "a.mcap")
    _write(tmp_path / "b.mcap")
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()
