"""int8 pilots: ONNX Runtime's static quantization of an exported folder, calibrated on frames
of the run the policy was trained in (`singer export-policy TARGET DIR --int8`).

Both graphs are quantized in the QDQ format: weights int8 per output channel, activations
uint8 with ranges from the calibration frames (min-max), the graphs' inputs and outputs still
float32, so `singer.deploy.Pilot` flies an int8 folder as it flies an fp32 one. The calibration
inputs are what the fp32 pilot feeds its graphs on those frames: the segmenter sees the frames
and their queries; SV-Net sees the fp32 segmenter's turbo image and centroid features with the
frames' recorded states and histories.

What quantization costs is measured, not assumed: the manifest records the largest heatmap and
command differences to the fp32 graphs on the calibration frames, and docs/deploy.md gives its
latency, size and paired outcomes beside fp32.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from singer.deploy import manifest as layout

CALIBRATION_FRAMES = 256
CALIBRATION_BATCH = 16


class QuantizeError(ValueError):
    """The folder cannot be quantized (bad calibration data, a graph ONNX Runtime's quantizer
    refuses). A `ValueError` with `exit_code = 2`."""

    exit_code = 2


def calibration_from_samples(samples_parquet, width: int, height: int, count: int = CALIBRATION_FRAMES) -> dict:
    """`count` rows of a samples table (docs/data-formats.md), evenly spaced over its row order
    (a pure function of the table): rgb (N, H, W, 3) uint8, states (N, 10), histories (N, 75),
    queries (N,)."""
    import pyarrow.parquet as pq

    table = pq.read_table(samples_parquet, columns=["rgb", "state", "history", "query"])
    n = table.num_rows
    if n == 0 or count < 1:
        raise QuantizeError(f"{samples_parquet}: no calibration frames ({n} rows, {count} asked for)")
    rows = np.unique(np.linspace(0, n - 1, min(count, n)).round().astype(np.int64))
    table = table.take(rows)
    raw = table.column("rgb").to_pylist()
    if any(len(b) != width * height * 3 for b in raw):
        raise QuantizeError(f"{samples_parquet}: frames are not {width}x{height} RGB, the pilot's camera")
    rgb = np.stack([np.frombuffer(b, np.uint8).reshape(height, width, 3) for b in raw])
    return {"rgb": rgb, "states": np.asarray(table.column("state").to_pylist(), np.float64),
            "histories": np.asarray(table.column("history").to_pylist(), np.float32),
            "queries": [str(q) for q in table.column("query").to_pylist()]}


def _graph_feeds(pilot, calibration: dict) -> tuple[list[dict], list[dict]]:
    """(segmenter feeds, policy feeds) per calibration batch, as the fp32 pilot computes them."""
    seg_batches, pol_batches = [], []
    n = len(calibration["rgb"])
    for start in range(0, n, CALIBRATION_BATCH):
        sl = slice(start, min(start + CALIBRATION_BATCH, n))
        rgb, queries = calibration["rgb"][sl], calibration["queries"][sl]
        seg_feeds = pilot.segmenter_feeds(rgb, queries)
        heat = pilot._segmenter.run(None, seg_feeds)[0]  # what `heatmaps` computes, on the feeds kept
        feats = pilot.centroid_features(heat)
        centroids = feats[:, pilot._centroid_inputs] if pilot.centroid_conditioned else None
        seg_batches.append(seg_feeds)
        pol_batches.append(pilot.policy_feeds(pilot.policy_image(rgb, heat), calibration["states"][sl],
                                              calibration["histories"][sl], centroids))
    return seg_batches, pol_batches


class _Reader:
    """onnxruntime.quantization's CalibrationDataReader over fixed feeds."""

    def __init__(self, batches: list[dict]) -> None:
        self._batches = batches
        self._next = 0

    def get_next(self):
        if self._next >= len(self._batches):
            return None
        self._next += 1
        return self._batches[self._next - 1]

    def rewind(self):
        self._next = 0


def _quantize_graph(source: Path, dest: Path, batches: list[dict], work: Path) -> None:
    prepared = work / f"prepared-{source.name}"
    with _quiet_root_logger():
        _prepare_and_quantize(source, prepared, dest, batches, work)


@contextlib.contextmanager
def _quiet_root_logger():
    """The quantizer warns through the root logger for every 1-d weight it leaves per-tensor."""
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)
    try:
        yield
    finally:
        root.setLevel(level)


def _prepare_and_quantize(source: Path, prepared: Path, dest: Path, batches: list[dict], work: Path) -> None:
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    try:
        # Shape inference and fusions first (ONNX Runtime's advice): the quantizer then sees
        # Conv + Relu as one node and knows every tensor's shape.
        quant_pre_process(str(source), str(prepared), skip_symbolic_shape=False)
    except Exception as e:  # noqa: BLE001 - its own exception types; the reason goes into the message
        raise QuantizeError(f"{source.name}: onnxruntime's quantizer cannot prepare the graph "
                            f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from e
    try:
        quantize_static(str(prepared), str(dest), _Reader(batches), quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax)
    except Exception as e:  # noqa: BLE001
        raise QuantizeError(f"{source.name}: static quantization failed "
                            f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from e
    finally:
        prepared.unlink(missing_ok=True)
        for extra in work.glob("*.onnx.data"):
            extra.unlink()


def _worst(a: list[np.ndarray], b: list[np.ndarray]) -> float:
    return float(max(np.max(np.abs(x.astype(np.float64) - y)) for x, y in zip(a, b)))


def quantize_pilot(fp32_dir, out_dir, calibration: dict, *, calibration_source: dict | None = None) -> dict:
    """Write `out_dir` (new, or an empty folder): the pilot of `fp32_dir` with both graphs
    quantized to int8, calibrated on `calibration` (`calibration_from_samples`). Returns the
    manifest, whose `quantization` section says how, on what, and how far the int8 graphs'
    heatmaps and commands lie from fp32's on the calibration frames."""
    from singer.deploy import Pilot
    from singer.policy.export import _io_spec

    fp32_dir, out_dir = Path(fp32_dir), Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise QuantizeError(f"{out_dir} exists and is not an empty folder; quantize into a new one")
    pilot = Pilot.from_dir(fp32_dir)
    n = len(calibration.get("rgb", ()))
    if n == 0 or any(len(calibration.get(k, ())) != n for k in ("states", "histories", "queries")):
        raise QuantizeError("calibration needs rgb, states, histories and queries, one per frame")
    seg_batches, pol_batches = _graph_feeds(pilot, calibration)
    manifest = json.loads((fp32_dir / layout.MANIFEST).read_text())
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.int8-", dir=out_dir.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(work, 0o777 & ~umask)
    try:
        scratch = work / ".scratch"
        scratch.mkdir()
        seg_file, pol_file = manifest["perception"]["segmenter"]["file"], manifest["policy"]["file"]
        _quantize_graph(fp32_dir / seg_file, work / seg_file, seg_batches, scratch)
        _quantize_graph(fp32_dir / pol_file, work / pol_file, pol_batches, scratch)
        shutil.rmtree(scratch)
        # The fused step graph stays out: the int8 pilot flies its two quantized graphs.
        step_file = (manifest.get("step") or {}).get("file")
        manifest["files"] = {name: entry for name, entry in manifest["files"].items() if name != step_file}
        if "step" in manifest:
            manifest["step"] = {"file": None, "what": manifest["step"].get("what"),
                                "reason": "an int8 pilot flies its two quantized graphs, with numpy between them"}
        for name in manifest["files"]:
            if name not in (seg_file, pol_file):
                shutil.copyfile(fp32_dir / name, work / name)
        seg_spec, pol_spec = _io_spec(work / seg_file), _io_spec(work / pol_file)
        for section, spec in ((manifest["perception"]["segmenter"], seg_spec), (manifest["policy"], pol_spec)):
            section.update(spec)
        manifest["files"] = {name: layout.file_entry(work / name) for name in manifest["files"]}
        (work / layout.MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True, allow_nan=False) + "\n")
        quantized = Pilot.from_dir(work)
        heat_fp32 = [pilot._segmenter.run(None, f)[0] for f in seg_batches]
        heat_int8 = [quantized._segmenter.run(None, f)[0] for f in seg_batches]
        cmd_fp32 = [pilot._policy.run(None, f)[0] for f in pol_batches]
        cmd_int8 = [quantized._policy.run(None, f)[0] for f in pol_batches]
        manifest["quantization"] = {
            "method": "onnxruntime static quantization, QDQ format, min-max calibration",
            "weights": "int8, per output channel", "activations": "uint8",
            "calibration": {"frames": n, "batch": CALIBRATION_BATCH, **(calibration_source or {})},
            "fp32_manifest_sha256": layout.file_entry(fp32_dir / layout.MANIFEST)["sha256"],
            "calibration_max_abs_difference": {
                "heatmap": round(_worst(heat_int8, heat_fp32), 6),
                "command_same_inputs": round(_worst(cmd_int8, cmd_fp32), 6)},
            "note": ("the command difference is SV-Net's alone, on the fp32 segmenter's images; in flight the "
                     "int8 segmenter's heatmaps feed it, so outcomes are compared by flying both"),
        }
        (work / layout.MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True, allow_nan=False) + "\n")
        if out_dir.exists():
            out_dir.rmdir()
        os.replace(work, out_dir)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return manifest
