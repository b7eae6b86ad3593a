"""The ONNX graphs of the networks a flight runs, and the exporter that checks them.

`SegmenterGraph` and `PolicyGraph` are what a flight computes from the segmenter and SV-Net;
`export_graph` exports a module with the first exporter whose graph reproduces torch on probe
batches. `singer.policy.onnx_loop` (`rollout.runtime: onnx`) and the pilot export
(`singer.policy.export`) both build on it. Kept apart from the pilot export so that the
training stages that fly (whose cache keys cover the code they import) do not depend on the
vehicle runtime `singer.deploy` or on the pilot's folder layout.
"""

from __future__ import annotations

import contextlib
import io
import logging
import re
import warnings
from pathlib import Path

import numpy as np
import torch
from torch import nn

from singer.policy.history import HISTORY_DIM
from singer.policy.svnet import COMMAND_STATE_INDEX, VISION_STATE_INDEX, SVNet

OPSET = 18  # singer.deploy.manifest.OPSET, the exported folder's (tests/policy/test_graphs.py checks they agree)

EXPORTERS = ("dynamo", "torchscript")
# Probe outputs must agree this closely with torch (float32 rounding of the same graph is ~1e-6).
PROBE_RTOL, PROBE_ATOL = 1e-4, 1e-5
PROBE_BATCHES = (1, 3)  # the example batch is 2: two other sizes show the batch axis is free

class ExportError(ValueError):
    """The policy or segmenter cannot be exported (both exporters failed, or the graph does not
    reproduce torch), or the destination is not usable. A `ValueError` with `exit_code = 2`."""

    exit_code = 2


class SegmenterGraph(nn.Module):
    """What a flight computes from the segmenter: `torch.sigmoid(model(rgb01, query_embed))`."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, rgb: torch.Tensor, query_embedding: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.model(rgb, query_embedding))


class PolicyGraph(nn.Module):
    """What a flight computes from SV-Net: the command head on `command_features` (and the
    arrival logit for a policy that has that output). `with_features`: the head's input as a
    second output too (what failure collection logs for IQL; `singer.policy.onnx_loop`)."""

    def __init__(self, model: SVNet, with_features: bool = False) -> None:
        super().__init__()
        self.model = model
        self.centroid = bool(model.config.centroid)
        self.arrival = model.arrival is not None
        self.with_features = bool(with_features)

    def forward(self, image, vision_state, command_state, history, centroid=None):
        features = self.model.command_features(image, vision_state, command_state, history,
                                               centroid if self.centroid else None)
        outputs = (self.model.command(features),) + ((features,) if self.with_features else ())
        if self.arrival:
            outputs += (self.model.arrival(features).squeeze(-1),)
        return outputs if len(outputs) > 1 else outputs[0]


@contextlib.contextmanager
def _quiet_logs():
    """torch logs a line per torchvision op that it cannot register (torchvision is not
    installed) and dumps whole graphs when an export fails: the manifest keeps the reason."""
    loggers = [logging.getLogger(name) for name in ["torch", *logging.root.manager.loggerDict]
               if name == "torch" or name.startswith("torch.")]
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        for logger, level in zip(loggers, levels):
            logger.setLevel(level)


def _first_line(error: BaseException) -> str:
    text = re.sub(r"\x1b\[[0-9;]*m", "", str(error)).strip().splitlines()  # torch colours its messages
    return f"{type(error).__name__}: {text[0] if text else ''}"[:300]


def _reason(error: BaseException) -> str:
    """The first line of the error and of its root cause (torch.onnx wraps the export's own)."""
    root = error
    while root.__cause__ is not None and root.__cause__ is not root:
        root = root.__cause__
    return _first_line(error) if root is error else f"{type(error).__name__} ({_first_line(root)})"[:400]


def _run_onnx(path: Path, names: list[str], args: tuple) -> list[np.ndarray]:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    session = ort.InferenceSession(str(path), sess_options=options, providers=["CPUExecutionProvider"])
    return session.run(None, {n: a.detach().numpy() for n, a in zip(names, args)})


def _probe_difference(module: nn.Module, path: Path, names: list[str], probes: list[tuple]) -> float:
    """The largest |onnxruntime - torch| over the probes; raises if any is beyond rounding."""
    worst = 0.0
    for args in probes:
        with torch.no_grad():
            ref = module(*args)
        ref = [r.numpy() for r in (ref if isinstance(ref, tuple) else (ref,))]
        got = _run_onnx(path, names, args)
        for r, g in zip(ref, got):
            if g.shape != r.shape:
                raise ExportError(f"the graph gives shape {g.shape} for a batch of {args[0].shape[0]}, torch {r.shape}")
            if not np.allclose(g, r, rtol=PROBE_RTOL, atol=PROBE_ATOL):
                raise ExportError(f"the graph does not reproduce torch on a probe batch of {args[0].shape[0]} "
                                  f"(max |difference| {float(np.max(np.abs(g - r))):.3g})")
            worst = max(worst, float(np.max(np.abs(g.astype(np.float64) - r))) if r.size else 0.0)
    return worst


def export_graph(module: nn.Module, example: tuple, probes: list[tuple], input_names: list[str],
                 output_names: list[str], path: Path, what: str, exporters=EXPORTERS) -> dict:
    """Export `module` to `path` (opset 18, dynamic axis 0 named "batch") with the first
    exporter of `exporters` whose graph reproduces torch on `probes`; returns the manifest's
    record of it: exporter, notes (why earlier exporters were passed over), probe difference."""
    module = module.eval()
    notes: list[str] = []
    for exporter in exporters:
        if exporter not in EXPORTERS:
            raise ExportError(f"unknown exporter {exporter!r}; known: {', '.join(EXPORTERS)}")
        path.unlink(missing_ok=True)
        try:
            # The exporters print progress, warn at every traced shape check and dump the graph
            # when they fail: the CLI says what happened in one line, and the manifest keeps why
            # an exporter was passed over.
            with torch.no_grad(), warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()), \
                    contextlib.redirect_stderr(io.StringIO()), _quiet_logs():
                warnings.simplefilter("ignore")
                if exporter == "dynamo":
                    batch = torch.export.Dim("batch", min=1)
                    torch.onnx.export(module, example, str(path), dynamo=True, opset_version=OPSET,
                                      input_names=input_names, output_names=output_names, external_data=False,
                                      dynamic_shapes=tuple({0: batch} for _ in example), verbose=False)
                else:
                    torch.onnx.export(module, example, str(path), dynamo=False, opset_version=OPSET,
                                      input_names=input_names, output_names=output_names,
                                      dynamic_axes={n: {0: "batch"} for n in (*input_names, *output_names)})
            difference = _probe_difference(module, path, input_names, probes)
        except Exception as error:  # noqa: BLE001 - any exporter failure is a reason to try the next
            notes.append(f"{exporter} exporter failed: {_reason(error)}")
            continue
        return {"exporter": exporter, "exporter_notes": notes, "probe_max_abs_difference": difference,
                "probe_batches": [int(p[0].shape[0]) for p in probes]}
    path.unlink(missing_ok=True)
    raise ExportError(f"cannot export the {what}: " + "; ".join(notes))


def _policy_inputs(model: SVNet, batch: int, generator: torch.Generator) -> tuple:
    w, h = model.config.image_size
    state = torch.randn(batch, 10, generator=generator)
    state[:, 6:10] = state[:, 6:10] / state[:, 6:10].norm(dim=1, keepdim=True)
    args = [torch.rand(batch, 3, h, w, generator=generator), state[:, list(VISION_STATE_INDEX)].contiguous(),
            state[:, list(COMMAND_STATE_INDEX)].contiguous(), torch.randn(batch, HISTORY_DIM, generator=generator)]
    if model.config.centroid:
        args.append(torch.rand(batch, 3, generator=generator) * 2 - 1)
    return tuple(args)


def _segmenter_inputs(config, width: int, height: int, batch: int, generator: torch.Generator) -> tuple:
    query = torch.randn(batch, config.embed_dim, generator=generator)
    return torch.rand(batch, 3, height, width, generator=generator), query / query.norm(dim=1, keepdim=True)
