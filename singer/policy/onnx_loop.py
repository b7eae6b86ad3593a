"""ONNX Runtime in the closed loop (`rollout.runtime: onnx`): SV-Net and the learned segmenter
exported in memory and run by onnxruntime inside the batched flights of DAgger, failure
collection and evaluation.

The flights stay the same code (`singer.learn.rollout.fly_policy_batch`); only the two
network forwards change engine. What is exported is what the torch path computes: the
sigmoid of the segmenter's logits, and SV-Net's command head on `command_features` in eval
mode, with the head's input (`features`, which failure collection logs for IQL) and the
arrival logit as further outputs. The inputs are converted as torch converts them (uint8
NHWC -> float32 NCHW / 255), so the two engines differ only by the rounding of their kernels.

The loop exports with the TorchScript exporter first: about 0.3 s a graph here, against 5-8 s
for the dynamo exporter (the one `singer export-policy` uses for a vehicle), and a DAgger
round exports anew in every worker. Either graph is checked against torch on probe batches
before it is used (`singer.policy.graphs.export_graph`).

ONNX Runtime's CPU kernels compute each row of a batch the same whatever the batch size
(checked bit for bit at sizes 1 to 64: `tests/policy/test_onnx_loop.py`), so the loop runs
the forwards on the running rows only, with no padding (`MIN_FORWARD_ROWS = 1`).
"""

from __future__ import annotations

import functools
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch import nn

from singer.policy.svnet import SVNet

LOOP_EXPORTERS = ("torchscript", "dynamo")
MIN_FORWARD_ROWS = 1  # rows are independent of the batch in ONNX Runtime: no padding


def _session(data: bytes, threads: int):
    import onnxruntime as ort

    options = ort.SessionOptions()
    # One thread, as the torch path runs in a flight worker (`singer.learn.jobs.fly_group`):
    # a fixed count also keeps the float sums, hence the flights, the same run to run.
    options.intra_op_num_threads = int(threads)
    options.inter_op_num_threads = 1
    return ort.InferenceSession(data, sess_options=options, providers=["CPUExecutionProvider"])


def _export(module: nn.Module, example: tuple, probes: list[tuple], inputs: list[str], outputs: list[str],
            what: str) -> tuple[bytes, dict]:
    """The graph's bytes and its export record, by the first loop exporter that reproduces torch."""
    from singer.policy.graphs import export_graph

    with tempfile.TemporaryDirectory(prefix="singer-onnx-loop-") as tmp:
        path = Path(tmp) / f"{what}.onnx"
        record = export_graph(module, example, probes, inputs, outputs, path, what, LOOP_EXPORTERS)
        return path.read_bytes(), record


def images_to_array(images: np.ndarray) -> np.ndarray:
    """uint8 (B, H, W, 3) -> float32 (B, 3, H, W) / 255: `images_to_tensor`'s conversion in numpy
    (the same IEEE float32 division)."""
    images = np.asarray(images)
    if images.dtype != np.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images must be uint8 (B, H, W, 3), got {images.dtype} {images.shape}")
    return np.ascontiguousarray(images.transpose(0, 3, 1, 2)).astype(np.float32) / np.float32(255.0)


class OnnxPolicyNet:
    """SV-Net's forward on ONNX Runtime, for `singer.policy.runtime.PolicyBatchRuntime`."""

    engine = "onnx"
    min_forward_rows = MIN_FORWARD_ROWS

    def __init__(self, model: SVNet, threads: int = 1) -> None:
        from singer.policy.graphs import PolicyGraph, _policy_inputs

        if not isinstance(model, SVNet):
            raise TypeError(f"OnnxPolicyNet expects an SVNet, got {type(model).__name__}")
        model = model.eval()
        self.config = model.config
        self.has_arrival = model.arrival is not None
        generator = torch.Generator().manual_seed(0)
        probes = [_policy_inputs(model, b, generator) for b in (2, 1, 3)]
        self.inputs = ["image", "vision_state", "command_state", "history", "centroid"][:5 if self.config.centroid else 4]
        outputs = ["command", "features", "arrival_logit"][:3 if self.has_arrival else 2]
        data, self.export_record = _export(PolicyGraph(model, with_features=True), probes[0], probes[1:],
                                           self.inputs, outputs, "policy")
        self._session = _session(data, threads)

    def forward(self, images: np.ndarray, vision_state: np.ndarray, command_state: np.ndarray, history: np.ndarray,
                centroid: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """(raw commands (R, 4) float64, head inputs (R, F) float32, arrival probabilities (R,) or None)."""
        feeds = {"image": images_to_array(images), "vision_state": np.asarray(vision_state, np.float32),
                 "command_state": np.asarray(command_state, np.float32), "history": np.asarray(history, np.float32)}
        if self.config.centroid:
            feeds["centroid"] = np.asarray(centroid, np.float32)
        out = self._session.run(None, feeds)
        arrival = None
        if self.has_arrival:
            arrival = 1.0 / (1.0 + np.exp(-out[2].astype(np.float64)))
        return out[0].astype(np.float64), out[1], arrival


class OnnxSegmenter:
    """The learned segmenter's `sigmoid(model(rgb, query))` on ONNX Runtime:
    `__call__(rgb uint8 (B, H, W, 3), query embeddings (B, D)) -> heatmaps (B, H, W) float32`."""

    def __init__(self, model: nn.Module, width: int, height: int, threads: int = 1) -> None:
        from singer.policy.graphs import SegmenterGraph, _segmenter_inputs

        model = model.eval()
        self.config = model.config
        generator = torch.Generator().manual_seed(0)
        probes = [_segmenter_inputs(model.config, int(width), int(height), b, generator) for b in (2, 1, 3)]
        data, self.export_record = _export(SegmenterGraph(model), probes[0], probes[1:], ["rgb", "query_embedding"],
                                           ["heatmap"], "segmenter")
        self._session = _session(data, threads)

    def __call__(self, rgb: np.ndarray, query_embeds: np.ndarray) -> np.ndarray:
        embeds = np.ascontiguousarray(query_embeds, np.float32)
        if embeds.shape != (len(rgb), self.config.embed_dim):
            raise ValueError(f"query embeddings must be ({len(rgb)}, {self.config.embed_dim}), got {embeds.shape}")
        return self._session.run(None, {"rgb": images_to_array(rgb), "query_embedding": embeds})[0]


def onnx_heatmap_backend(backend, width: int, height: int, threads: int = 1):
    """A learned backend (`singer.perception.backend.LearnedBackend`) whose segmenter runs on ONNX
    Runtime; any other backend is returned as it is (the similarity oracle runs no network;
    CLIPSeg stays on torch)."""
    from singer.perception.backend import LearnedBackend

    if not isinstance(backend, LearnedBackend):
        return backend
    return _onnx_backend_class()(backend, OnnxSegmenter(backend.model, width, height, threads))


@functools.lru_cache(maxsize=1)
def _onnx_backend_class():
    """`LearnedBackend` with its forwards on ONNX Runtime (the same checks, the same embeddings).
    A subclass here, not a switch in singer.perception: the stages that never fly a policy keep
    their code, hence their keys."""
    from singer.perception.backend import LearnedBackend, _check_query, _check_rgb
    from singer.perception.errors import PerceptionConfigError

    class OnnxLearnedBackend(LearnedBackend):
        def __init__(self, backend: LearnedBackend, runner: OnnxSegmenter) -> None:
            super().__init__(backend.model, backend.text_encoder, batch_size=backend.batch_size)
            self.runner = runner

        def heatmaps(self, rgb, label_weights, query):
            rgb = _check_rgb(rgb)
            embed = self.text_encoder.embed_one(_check_query(query))
            return self.runner(rgb, np.broadcast_to(embed, (rgb.shape[0], embed.shape[-1])))

        def heatmaps_rows(self, rgb, label_weights, queries):
            rgb = _check_rgb(rgb)
            queries = [_check_query(q) for q in queries]
            if len(queries) != rgb.shape[0]:
                raise PerceptionConfigError(f"heatmaps_rows needs one query per frame, got {len(queries)} for "
                                            f"{rgb.shape[0]}")
            embeds = {q: self.text_encoder.embed_one(q) for q in set(queries)}
            return self.runner(rgb, np.stack([embeds[q] for q in queries]))

    return OnnxLearnedBackend
