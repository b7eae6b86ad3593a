"""`singer show` summaries per format: Parquet, JSON, MCAP, safetensors."""

from __future__ import annotations

import json
import struct

from singer.pipeline.inspect import describe, format_text, show_entry


def test_parquet_schema_rows_and_head(tmp_path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = tmp_path / "t.parquet"
    pq.write_table(pa.table({"pos_m": [[1.0, 2.0, 3.0]] * 7, "id": list(range(7))}), path)
    info = describe(path, "t.parquet")
    assert info["format"] == "parquet" and info["rows"] == 7 and info["columns"] == ["pos_m", "id"]
    assert info["head"][0] == {"pos_m": [1.0, 2.0, 3.0], "id": 0} and len(info["head"]) == 5


def test_format_is_sniffed_without_a_file_name(tmp_path):
    path = tmp_path / "blob"
    path.write_text(json.dumps({"a": 1}))
    assert describe(path, None) == {"format": "json", "content": {"a": 1}}


def test_mcap_channels_and_message_counts(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "log.mcap"
    with open(path, "wb") as handle:
        writer = Writer(handle)
        writer.start()
        schema = writer.register_schema("foxglove.PoseInFrame", "jsonschema", b"{}")
        pose = writer.register_channel("/pose", "json", schema)
        image = writer.register_channel("/camera", "json", schema)
        for i in range(3):
            writer.add_message(pose, log_time=i, data=b"{}", publish_time=i)
        writer.add_message(image, log_time=5, data=b"{}", publish_time=5)
        writer.finish()
    info = describe(path, "log.mcap")
    counts = {c["topic"]: c["messages"] for c in info["channels"]}
    assert counts == {"/pose": 3, "/camera": 1}
    assert info["channels"][0]["schema"] == "foxglove.PoseInFrame"


def test_safetensors_header_is_read_without_loading(tmp_path):
    header = json.dumps({"w": {"dtype": "F32", "shape": [2, 3], "data_offsets": [0, 24]}}).encode()
    path = tmp_path / "m.safetensors"
    path.write_bytes(struct.pack("<Q", len(header)) + header + bytes(24))
    info = describe(path, "m.safetensors")
    assert info["tensors"] == [{"name": "w", "dtype": "F32", "shape": [2, 3]}]
    entry = show_entry("bc.weights", {"hash": "0" * 64, "size": path.stat().st_size, "file": "m.safetensors"}, path)
    assert entry["name"] == "weights" and "F32" in format_text(entry)
