"""int8 pilots: static quantization of an exported folder, calibrated on a samples table."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "deploy"))

from deploy_helpers import HEIGHT, QUERIES, WIDTH, random_models, write_embeddings  # noqa: E402
from singer.policy.quantize import QuantizeError, calibration_from_samples, quantize_pilot  # noqa: E402


def _samples(path: Path, n: int, width: int = WIDTH, height: int = HEIGHT, seed: int = 0) -> Path:
    rng = np.random.default_rng(seed)
    state = np.zeros((n, 10), np.float32)
    state[:, 2], state[:, 6] = rng.uniform(1.0, 1.4, n), 1.0
    table = pa.table({
        "rgb": [rng.integers(0, 256, height * width * 3, dtype=np.uint8).tobytes() for _ in range(n)],
        "state": pa.array(list(state), pa.list_(pa.float32(), 10)),
        "history": pa.array(list(rng.normal(size=(n, 75)).astype(np.float32)), pa.list_(pa.float32(), 75)),
        "query": [QUERIES[i % len(QUERIES)] for i in range(n)],
        "step": np.arange(n)})
    pq.write_table(table, path)
    return path


@pytest.fixture(scope="module")
def fp32(tmp_path_factory):
    import torch

    from singer.policy.export import export_pilot

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("fp32")
    policy, segmenter = random_models(0)
    export_pilot(root / "pilot", policy, segmenter, write_embeddings(root / "e.npz"), exporters=("torchscript",))
    return root / "pilot"


def test_calibration_rows_are_evenly_spaced_and_checked(tmp_path):
    samples = _samples(tmp_path / "s.parquet", 10)
    cal = calibration_from_samples(samples, WIDTH, HEIGHT, 4)
    rows = pq.read_table(samples, columns=["query"]).column("query").to_pylist()
    assert cal["rgb"].shape == (4, HEIGHT, WIDTH, 3) and cal["rgb"].dtype == np.uint8
    assert cal["states"].shape == (4, 10) and cal["histories"].shape == (4, 75)
    assert cal["queries"] == [rows[i] for i in (0, 3, 6, 9)]
    assert len(calibration_from_samples(samples, WIDTH, HEIGHT, 50)["queries"]) == 10
    with pytest.raises(QuantizeError, match="not 32x24 RGB"):
        calibration_from_samples(samples, 32, 24, 4)


def test_an_int8_pilot_flies_smaller_within_a_recorded_distance_of_fp32(fp32, tmp_path):
    import onnx

    from singer.deploy import Pilot

    cal = calibration_from_samples(_samples(tmp_path / "s.parquet", 48), WIDTH, HEIGHT)
    manifest = quantize_pilot(fp32, tmp_path / "int8", cal, calibration_source={"augment_key": "k" * 64})
    q = manifest["quantization"]
    assert q["calibration"] == {"frames": 48, "batch": 16, "augment_key": "k" * 64}
    assert q["fp32_manifest_sha256"] == json.loads((tmp_path / "int8" / "manifest.json").read_text())[
        "quantization"]["fp32_manifest_sha256"]
    diff = q["calibration_max_abs_difference"]
    assert 0 < diff["heatmap"] < 0.5 and 0 < diff["command_same_inputs"] < 1.0
    for name in ("policy.onnx", "segmenter.onnx"):
        ops = {node.op_type for node in onnx.load(str(tmp_path / "int8" / name)).graph.node}
        assert {"QuantizeLinear", "DequantizeLinear"} <= ops, name
    sizes = {name: (tmp_path / "int8" / name).stat().st_size / (fp32 / name).stat().st_size
             for name in ("policy.onnx", "segmenter.onnx")}
    assert sizes["policy.onnx"] < 0.4, sizes
    pilot, reference = Pilot.from_dir(tmp_path / "int8"), Pilot.from_dir(fp32)
    state = cal["states"][0]
    for p in (pilot, reference):
        p.reset(state, 0.0)
    for k in range(5):
        command = pilot.act(cal["rgb"][k], state, "green clock")
        expected = reference.act(cal["rgb"][k], state, "green clock")
        assert np.all(np.isfinite(command)) and command.shape == (4,)
        assert np.max(np.abs(command - expected)) < 1.0  # int8, not another policy
    heat = pilot.heatmaps(cal["rgb"][:16], cal["queries"][:16])
    assert np.max(np.abs(heat - reference.heatmaps(cal["rgb"][:16], cal["queries"][:16]))) <= diff["heatmap"] + 1e-6


def test_bad_input_leaves_no_folder(fp32, tmp_path):
    cal = calibration_from_samples(_samples(tmp_path / "s.parquet", 8), WIDTH, HEIGHT)
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("x")
    with pytest.raises(QuantizeError, match="exists and is not an empty folder"):
        quantize_pilot(fp32, tmp_path / "full", cal)
    with pytest.raises(QuantizeError, match="one per frame"):
        quantize_pilot(fp32, tmp_path / "out", {**cal, "queries": cal["queries"][:3]})
    assert not (tmp_path / "out").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["full", "s.parquet"]


def test_the_cli_default_calibration_count_is_the_quantizers():
    from singer.cli import build_parser
    from singer.policy.quantize import CALIBRATION_FRAMES

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command" or getattr(a, "choices", None))
    export = sub.choices["export-policy"]
    option = next(a for a in export._actions if a.dest == "calibration_frames")
    assert option.default is None and f"{CALIBRATION_FRAMES})" in option.help
