"""Export a policy and the segmenter it flies with for a vehicle: ONNX graphs plus a manifest.

`export_pilot(DIR, policy, segmenter, embeddings)` writes the folder that
`singer.deploy.Pilot.from_dir` flies from, without torch and without the store:

    segmenter.onnx       the text-conditioned segmenter: (rgb, query_embedding) -> heatmap
    policy.onnx          SV-Net: (image, vision_state, command_state, history[, centroid]) -> command
    step.onnx            both, with the centroid features and the turbo image between them: one
                         control step in one graph (what `Pilot.step` runs; optional)
    text_embeddings.npz  the query (and label) embeddings the flights used, as perception_train wrote them
    colormap.npy         the turbo table (256, 3) uint8 that turns a quantized heatmap into the policy's image
    manifest.json        names, shapes, dtypes, every pre- and post-processing constant, sources, sha256s

What is exported is what a flight runs (`singer.learn.rollout.fly_policy_batch` with the
learned backend): the sigmoid of the segmenter's logits, and SV-Net's command head on
`command_features` in eval mode (no dropout), both with a dynamic batch axis. Each graph comes
from the dynamo exporter (opset 18); a module it cannot export falls back to the TorchScript
exporter, and the manifest says which one made each file and why. Either way the graph is run
in onnxruntime on probe batches of two sizes beside torch before it is kept: a trace that
froze a data-dependent branch or lost the batch axis is refused (`ExportError`, exit 2)
instead of shipped. The text encoder is not exported (see `TEXT_ENCODER_NOTE`).

The folder is written aside and renamed into place at the end, so a failed export leaves none.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch import nn

from singer.deploy import manifest as layout
from singer.deploy.features import FEATURE_NAMES
from singer.deploy.history import FRAME_LAYOUT
from singer.policy.graphs import (  # noqa: F401  (re-exported: the names the exporter's users import)
    EXPORTERS, PROBE_BATCHES, ExportError, PolicyGraph, SegmenterGraph, _first_line, _policy_inputs,
    _segmenter_inputs, export_graph)
from singer.policy.history import FRAME_DIM, HISTORY_DIM, HISTORY_FRAMES, HOVER_COMMAND, NOMINAL_DT
from singer.policy.svnet import COMMAND_STATE_INDEX, VISION_STATE_INDEX, SVNet

TEXT_ENCODER_NOTE = (
    "not exported: MiniLM's WordPiece tokenizer is Python, not an ONNX graph, so a vehicle would "
    "need the transformers stack anyway; the pilot flies to the texts in text_embeddings.npz, the "
    "vectors perception_train computed (one string per batch, L2-normalized) and the flights used")


class StepGraph(nn.Module):
    """One control step in one graph, as `singer.deploy.Pilot.step` computes it from the two
    graphs and numpy: RGB uint8 (B, H, W, 3) / 255 -> the segmenter's heatmap -> its centroid
    features in float64 (the `percentile`-th percentile by numpy's linear interpolation, as
    `singer.perception.features`) -> the turbo image of the quantized heatmap -> SV-Net. One
    onnxruntime call instead of two plus the numpy between them is what takes the pilot's step
    under a third of torch eager's (bench deploy)."""

    def __init__(self, policy: SVNet, segmenter: nn.Module, colormap: np.ndarray, percentile: float) -> None:
        super().__init__()
        self.segmenter, self.policy = SegmenterGraph(segmenter), PolicyGraph(policy)
        self.width, self.height = policy.config.image_size
        self.heatmap_image = policy.config.image_kind == "heatmap"
        n = self.width * self.height
        # numpy's "linear" percentile: virtual index (n - 1) q between the sorted values at its
        # floor and the next, lerped as numpy's _lerp does (from the upper end when gamma >= 0.5).
        virtual = (n - 1) * (float(percentile) / 100.0)
        below = min(int(np.floor(virtual)), n - 1)
        self.gamma = float(virtual - below)
        self.top_k = n - below              # the largest values down to the sorted one at `below`
        self.has_next = below + 1 < n
        table = np.asarray(colormap, dtype=np.uint8)
        # The image the two-graph path feeds: lut[level] as float32 / 255 (the same IEEE division).
        self.register_buffer("colormap01", torch.from_numpy(table.astype(np.float32) / np.float32(255.0)))
        self.register_buffer("xs", torch.from_numpy(np.tile(np.arange(self.width) + 0.5, self.height)))
        self.register_buffer("ys", torch.from_numpy(np.repeat(np.arange(self.height) + 0.5, self.width)))

    def centroid_features(self, heatmap: torch.Tensor) -> torch.Tensor:
        """(B, H, W) float32 -> (B, 4) float32: bearing, elevation, size, confidence."""
        flat = heatmap.reshape(heatmap.shape[0], -1).to(torch.float64)
        top = torch.topk(flat, self.top_k, dim=1).values
        low = top[:, self.top_k - 1:self.top_k]
        high = top[:, self.top_k - 2:self.top_k - 1] if self.has_next else low
        step = high - low
        threshold = low + step * self.gamma if self.gamma < 0.5 else high - step * (1.0 - self.gamma)
        peak, floor = flat.max(dim=1).values, flat.min(dim=1).values
        above = flat > threshold
        plateau = ~above.any(dim=1, keepdim=True)
        mask = above | (plateau & (flat >= threshold))  # Where on booleans has no onnxruntime kernel
        zeros = torch.zeros_like(flat)
        weights = torch.where(mask, flat, zeros)
        mass = weights.sum(dim=1)
        valid = (peak > floor) & (mass > 0.0)
        safe_mass = torch.where(valid, mass, torch.ones_like(mass))
        cx, cy = (weights @ self.xs) / safe_mass, (weights @ self.ys) / safe_mass
        count_in = mask.to(torch.float64).sum(dim=1)
        mean_in = mass / torch.clamp(count_in, min=1.0)
        mean_out = torch.where(mask, zeros, flat).sum(dim=1) / torch.clamp(flat.shape[1] - count_in, min=1.0)
        contrast = torch.clamp((mean_in - mean_out) / torch.where(mean_in > 0.0, mean_in, torch.ones_like(mean_in)),
                               0.0, 1.0)
        none = torch.zeros_like(mass)
        features = (2.0 * cx / self.width - 1.0, 2.0 * cy / self.height - 1.0,
                    torch.clamp(mass / (self.height * self.width), 0.0, 1.0), torch.clamp(peak, 0.0, 1.0) * contrast)
        return torch.stack([torch.where(valid, f, none) for f in features], dim=1).to(torch.float32)

    def forward(self, rgb, query_embedding, vision_state, command_state, history):
        rgb01 = rgb.permute(0, 3, 1, 2).to(torch.float32) / 255.0
        heatmap = self.segmenter(rgb01, query_embedding)
        features = self.centroid_features(heatmap)
        if self.heatmap_image:
            levels = torch.round(torch.clamp(heatmap, 0.0, 1.0) * 255.0).to(torch.int64)  # half to even, as np.rint
            image = self.colormap01[levels].permute(0, 3, 1, 2)
        else:
            image = rgb01
        out = self.policy(image, vision_state, command_state, history, features[:, :3])
        command, arrival = (out[0], out[1]) if isinstance(out, tuple) else (out, None)
        return (command, heatmap, features) + ((arrival,) if arrival is not None else ())


def _io_spec(path: Path) -> dict:
    """Inputs and outputs of an ONNX file as the manifest lists them (read from the graph)."""
    import onnx

    model = onnx.load(str(path), load_external_data=False)
    initializers = {i.name for i in model.graph.initializer}

    def entries(values):
        out = []
        for v in values:
            if v.name in initializers:
                continue
            t = v.type.tensor_type
            shape = [d.dim_value if d.HasField("dim_value") else "batch" for d in t.shape.dim]
            out.append({"name": v.name, "shape": shape,
                        "dtype": str(onnx.helper.tensor_dtype_to_np_dtype(t.elem_type))})
        return out

    opsets = {o.domain or "ai.onnx": int(o.version) for o in model.opset_import}
    return {"inputs": entries(model.graph.input), "outputs": entries(model.graph.output), "opset": opsets.get("ai.onnx")}


def _step_inputs(policy: SVNet, seg_config, batch: int, generator: torch.Generator) -> tuple:
    w, h = policy.config.image_size
    rgb = torch.randint(0, 256, (batch, h, w, 3), generator=generator, dtype=torch.uint8)
    _, query = _segmenter_inputs(seg_config, w, h, batch, generator)
    _, vision_state, command_state, history, *_ = _policy_inputs(policy, batch, generator)
    return rgb, query, vision_state, command_state, history


def _export_step(policy: SVNet, segmenter: nn.Module, seg_config, percentile: float, work: Path,
                 generator: torch.Generator, exporters) -> dict:
    """The fused step graph (`StepGraph`), or, when no exporter makes one that reproduces
    torch, the reason: the pilot then flies the two graphs, which are checked on their own."""
    graph = StepGraph(policy, segmenter, turbo_table(), percentile).eval()
    probes = [_step_inputs(policy, seg_config, b, generator) for b in (2, *PROBE_BATCHES)]
    outputs = list(layout.STEP_OUTPUTS[:4 if policy.arrival is not None else 3])
    try:
        record = export_graph(graph, probes[0], probes[1:], list(layout.STEP_INPUTS), outputs,
                              work / layout.STEP_FILE, "step graph", exporters)
    except ExportError as error:
        return {"file": None, "reason": f"{error}; the pilot flies the two graphs, with numpy between them"}
    return {"file": layout.STEP_FILE, **_io_spec(work / layout.STEP_FILE), **record}


def turbo_table() -> np.ndarray:
    from singer.perception.colormap import turbo

    return turbo(np.arange(256, dtype=np.uint8)[None, :])[0]


def _camera(width: int, height: int) -> dict:
    from singer.sim import frames
    from singer.sim.camera import Camera

    cam = Camera.scaled(width, height)
    return {"width": cam.width, "height": cam.height, "fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy,
            "model": "pinhole, no distortion: the training renders' camera",
            "reference": {"width": frames.CAMERA_WIDTH, "height": frames.CAMERA_HEIGHT, "fx": frames.CAMERA_FX,
                          "fy": frames.CAMERA_FY, "cx": frames.CAMERA_CX, "cy": frames.CAMERA_CY,
                          "scaling": "fx * W / 640, fy * H / 360; c about the pixel corner: (c + 0.5) * s - 0.5"},
            "offset_body_m": frames.CAMERA_OFFSET_BODY.tolist(),
            "body_from_camera": frames.BODY_FROM_CAMERA.tolist(),
            "axes": "looks along body +x; image u = right (body -y), v = down (body -z)",
            "frame": "RGB uint8 (height, width, 3), row 0 at the top, as the renderer's rgb rounded to 0..255"}


def _static_sections(policy: SVNet, percentile: float) -> dict:
    from singer.sim import frames

    cfg = policy.config
    return {
        "state": {
            "dim": frames.STATE_DIM,
            "layout": ["px", "py", "pz", "vx", "vy", "vz", "qw", "qx", "qy", "qz"],
            "units": "m, m/s, unit quaternion",
            "frames": ("world z-up (gravity (0, 0, -9.81)); body x forward, y left, z up; q (w, x, y, z) "
                       "rotates body to world; v in the world frame"),
            "vision_state_index": list(VISION_STATE_INDEX),
            "command_state_index": list(COMMAND_STATE_INDEX),
            "to_policy": "the state indexed as above, float64 -> float32",
        },
        "history": {
            "frames": HISTORY_FRAMES, "frame_dim": FRAME_DIM, "dim": HISTORY_DIM,
            "frame_layout": [list(f) for f in FRAME_LAYOUT],
            "order": "oldest frame first; the newest frame ends at the current state; flattened frame by frame",
            "frame": ("dt = t_j - t_(j-1); v_j; v_j - v_(j-1); q_(j-1)^-1 * q_j (wxyz, sign with w >= 0); "
                      "the command executed between j-1 and j (clipped), in float64, then float32"),
            "start_fill": {"dt_s": NOMINAL_DT, "velocity": "the first state's", "delta_velocity": [0.0, 0.0, 0.0],
                           "relative_quaternion_wxyz": [1.0, 0.0, 0.0, 0.0], "command": HOVER_COMMAND.tolist(),
                           "rule": "every frame that would need a state before the first one"},
            "input_scale": "fixed per-value scaling inside policy.onnx (dt and delta v x 20, rates / 5)",
        },
        "control": {
            "rate_hz": frames.CONTROL_HZ,
            "command": ["collective_thrust", "body_rate_x_rad_s", "body_rate_y_rad_s", "body_rate_z_rad_s"],
            "thrust_bounds": list(frames.THRUST_BOUNDS),
            "rate_bound_rad_s": frames.RATE_BOUND,
            "hover_thrust": frames.HOVER_THRUST,
            "thrust_full_scale_n": frames.THRUST_N,
            "mass_kg": frames.MASS_KG,
            "clipping": "policy.onnx gives the raw command; thrust is clipped to thrust_bounds, rates to +-rate_bound",
        },
        "centroid": {
            "features": list(FEATURE_NAMES),
            "policy_inputs": list(FEATURE_NAMES[:3]) if cfg.centroid else [],
            "computed_on": "the segmenter's float32 heatmap (not the quantized one), in float64",
            "percentile": percentile,
            "percentile_method": "linear interpolation (numpy.percentile's default)",
            "mask": "M = pixels with H > P; if that is empty (a plateau at the maximum), H >= P",
            "pixel_centres": "pixel (x, y) at (x + 0.5, y + 0.5)",
            "bearing": "2 cx / width - 1, cx = sum_M (x + 0.5) H / sum_M H; + right",
            "elevation": "2 cy / height - 1; + down",
            "size": "sum_M H / (width * height), clipped to [0, 1]",
            "confidence": "clip(max H, 0, 1) * clip((mean_M H - mean_notM H) / mean_M H, 0, 1)",
            "degenerate": "max H == min H, or no mass in M: all four are 0",
            "to_policy": "bearing, elevation, size as float32",
        },
    }


def export_pilot(out_dir, policy: SVNet, segmenter: nn.Module, embeddings, *, queries=None, source: dict | None = None,
                 exporters=EXPORTERS, step_graph: bool = True) -> dict:
    """Write the pilot folder `out_dir` (which must not exist, or be empty) for `policy` (an
    SVNet) flying on `segmenter`'s heatmaps, with the text embeddings file `embeddings`
    (perception_train's text_embeddings.npz, copied byte for byte). `queries`: the texts the
    pilot is for (default: every text in the file); `source`: provenance for the manifest;
    `step_graph` False: no step.onnx (what the int8 quantizer starts from, which drops it).
    Returns the manifest."""
    from singer.perception.features import PERCENTILE
    from singer.perception.text import EMBED_DIM, load_embeddings

    out_dir = Path(out_dir)
    if out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir())):
        raise ExportError(f"{out_dir} exists and is not an empty folder; export into a new one")
    if not isinstance(policy, SVNet):
        raise ExportError(f"the policy must be an SVNet, got {type(policy).__name__}")
    width, height = policy.config.image_size
    seg_config = getattr(segmenter, "config", None)
    if seg_config is None or getattr(seg_config, "embed_dim", None) != EMBED_DIM:
        raise ExportError(f"the segmenter must be a TextSegmenter on {EMBED_DIM}-d text embeddings")
    embeddings = Path(embeddings)
    try:
        texts, vectors = load_embeddings(embeddings)
    except (OSError, ValueError, KeyError) as e:
        raise ExportError(f"cannot read the text embeddings {embeddings}: {_first_line(e)}") from e
    if vectors.shape != (len(texts), EMBED_DIM):
        raise ExportError(f"{embeddings}: {vectors.shape} vectors for {len(texts)} texts of {EMBED_DIM} dimensions")
    queries = list(texts if queries is None else queries)
    missing = [q for q in queries if q not in texts]
    if missing:
        raise ExportError(f"{embeddings} has no embedding for the queries {missing}")

    policy, segmenter = policy.eval(), segmenter.eval()
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.export-", dir=out_dir.parent))
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(work, 0o777 & ~umask)  # mkdtemp's 0700 is for the temporary name, not for the folder shipped
    try:
        generator = torch.Generator().manual_seed(0)  # the probes: any inputs do; fixed ones repeat
        seg_graph = SegmenterGraph(segmenter)
        seg_probes = [_segmenter_inputs(seg_config, width, height, b, generator) for b in (2, *PROBE_BATCHES)]
        seg_record = export_graph(seg_graph, seg_probes[0], seg_probes[1:], list(layout.SEGMENTER_INPUTS),
                                  list(layout.SEGMENTER_OUTPUTS), work / layout.SEGMENTER_FILE, "segmenter", exporters)
        pol_graph = PolicyGraph(policy)
        pol_probes = [_policy_inputs(policy, b, generator) for b in (2, *PROBE_BATCHES)]
        inputs = list(layout.POLICY_INPUTS[:5 if policy.config.centroid else 4])
        outputs = list(layout.POLICY_OUTPUTS[:2 if pol_graph.arrival else 1])
        pol_record = export_graph(pol_graph, pol_probes[0], pol_probes[1:], inputs, outputs,
                                  work / layout.POLICY_FILE, "policy", exporters)
        step_record = (_export_step(policy, segmenter, seg_config, PERCENTILE, work, generator, exporters) if step_graph
                       else {"file": None, "reason": "not asked for (export_pilot(step_graph=False))"})
        shutil.copyfile(embeddings, work / layout.EMBEDDINGS_FILE)
        np.save(work / layout.COLORMAP_FILE, turbo_table(), allow_pickle=False)

        manifest = _manifest(policy, seg_config, work, seg_record, pol_record, step_record, queries, texts,
                             PERCENTILE, source)
        (work / layout.MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True, allow_nan=False) + "\n")
        if out_dir.exists():
            out_dir.rmdir()  # empty (checked above): rename needs the name free
        os.replace(work, out_dir)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return manifest


def _manifest(policy: SVNet, seg_config, work: Path, seg_record: dict, pol_record: dict, step_record: dict,
              queries: list[str], texts: list[str], percentile: float, source: dict | None) -> dict:
    import onnx
    import onnxruntime

    import singer

    cfg = policy.config
    width, height = cfg.image_size
    manifest = {
        "format": layout.FORMAT,
        "exported_with": {"singer": singer.__version__, "torch": torch.__version__, "onnx": onnx.__version__,
                          "onnxruntime": onnxruntime.__version__, "opset": layout.OPSET},
        "source": dict(source or {}),
        "camera": _camera(width, height),
        "perception": {
            "backend": "learned (perception_train's text-conditioned segmenter)",
            "segmenter": {"file": layout.SEGMENTER_FILE, **_io_spec(work / layout.SEGMENTER_FILE), **seg_record,
                          "input_scale": 255.0,
                          "input": "RGB uint8 (B, H, W, 3) -> float32 (B, 3, H, W) / input_scale",
                          "normalization_in_graph": {"pixel_mean": list(seg_config.pixel_mean),
                                                     "pixel_std": list(seg_config.pixel_std),
                                                     "rule": "(x - pixel_mean) / pixel_std per channel"},
                          "output": "heatmap in [0, 1]: the sigmoid of the logits, at the input resolution",
                          "config": seg_config.to_json_dict()},
            "text": {"file": layout.EMBEDDINGS_FILE, "dim": int(seg_config.embed_dim), "queries": queries,
                     "texts": texts, "arrays": {"texts": "unicode (N,)", "vectors": "float32 (N, dim), unit L2 norm"},
                     "encoder_exported": False, "encoder": TEXT_ENCODER_NOTE},
        },
        "policy": {"file": layout.POLICY_FILE, **_io_spec(work / layout.POLICY_FILE), **pol_record,
                   "image_kind": cfg.image_kind,
                   "image": ("turbo colour of the quantized heatmap" if cfg.image_kind == "heatmap" else "the RGB frame")
                   + ", uint8 (B, H, W, 3) -> float32 (B, 3, H, W) / image_scale",
                   "image_scale": 255.0,
                   "quantization": "levels = uint8(rint(clip(heatmap, 0, 1) * 255)) in float32",
                   "colormap_file": layout.COLORMAP_FILE,
                   "colormap": "OpenCV COLORMAP_TURBO in RGB order, (256, 3) uint8, indexed by the level",
                   "centroid": bool(cfg.centroid), "arrival": policy.arrival is not None,
                   "command_output": "raw (before clipping)",
                   "arrival_output": "logit; the probability is its sigmoid" if policy.arrival is not None else None,
                   "config": cfg.to_dict(), "frozen": list(policy.frozen_parts)},
        "step": {**step_record,
                 "what": ("optional: one control step in one graph, (rgb uint8 (B, H, W, 3), query_embedding, "
                          "vision_state, command_state, history) -> (raw command, heatmap, centroid features (B, 4)"
                          "[, arrival logit]): the segmenter, the centroid features in float64, the turbo image and "
                          "SV-Net with the constants of the sections above; the runtime flies it when 'file' is set "
                          "and the two graphs otherwise (file null: 'reason' says why)")},
        **_static_sections(policy, float(percentile)),
    }
    files = (layout.SEGMENTER_FILE, layout.POLICY_FILE, layout.EMBEDDINGS_FILE, layout.COLORMAP_FILE)
    files += (layout.STEP_FILE,) if step_record.get("file") else ()
    manifest["files"] = {name: layout.file_entry(work / name) for name in files}
    return manifest


def export_pilot_files(out_dir, *, policy_weights, policy_config, segmenter_weights, segmenter_config, embeddings,
                       queries=None, source: dict | None = None, exporters=EXPORTERS, step_graph: bool = True) -> dict:
    """`export_pilot` from the files a flight loads (`singer.learn.world.load_policy_model`
    and `load_heatmap_backend`); the manifest's source gets each input file's sha256."""
    from singer.perception.segmenter import load_segmenter
    from singer.policy.io import load_policy, load_policy_config

    inputs = {"policy.weights": policy_weights, "policy.config": policy_config,
              "segmenter.weights": segmenter_weights, "segmenter.config": segmenter_config,
              "segmenter.embeddings": embeddings}
    for name, path in inputs.items():
        if not Path(path).is_file():
            raise ExportError(f"{name}: {path} does not exist")
    try:
        model = load_policy(Path(policy_weights), Path(policy_config))
        meta = load_policy_config(Path(policy_config)).get("meta", {})
        segmenter = load_segmenter(Path(segmenter_weights), Path(segmenter_config))
    except (ValueError, OSError) as e:
        raise ExportError(f"cannot load what the flights load: {_first_line(e)}") from e
    source = dict(source or {})
    source.setdefault("policy_meta", meta)
    source["files"] = {name: {"file": Path(path).name, **layout.file_entry(path)} for name, path in inputs.items()}
    return export_pilot(out_dir, model, segmenter, embeddings, queries=queries, source=source, exporters=exporters,
                        step_graph=step_graph)
