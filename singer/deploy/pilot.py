"""`Pilot`: an exported policy flown from (RGB frame, state estimate, query text) to a command.

One control step, as the training's closed loop (`singer.learn.rollout.fly_policy_batch`)
takes it: the segmenter's heatmap of the frame for the query, its centroid features, the
turbo image of the quantized heatmap (or the RGB itself, for an RGB policy), the history
buffer advanced by the command executed since the last step, then SV-Net, and the command
clipped to the input bounds. numpy and onnxruntime only: nothing here imports torch.

An export's `step.onnx` holds that whole step in one graph (the centroid features in float64,
as numpy computes them); `step` runs it when the folder has it, and the two graphs with the
numpy copies of the features and colour map otherwise (an int8 folder, an older export).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from singer.deploy import manifest as layout
from singer.deploy.colormap import colorize
from singer.deploy.errors import PilotError, UnknownQueryError
from singer.deploy.features import FEATURE_NAMES, centroid_features_batch
from singer.deploy.history import COMMAND_DIM, FRAME_LAYOUT, STATE_DIM, HistoryBuffer, check_vector


def _session(path: Path, threads: int | None, providers):
    import onnxruntime as ort

    options = ort.SessionOptions()
    if threads is not None:
        # A fixed thread count keeps the float sums, hence the commands, the same run to run.
        options.intra_op_num_threads = int(threads)
        options.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(str(path), sess_options=options,
                                    providers=list(providers) if providers else ["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types for a broken graph
        raise PilotError(f"{path}: onnxruntime cannot load it ({type(e).__name__}: {str(e).splitlines()[0]})") from e


def _check_io(session, spec: dict, what: str) -> None:
    """The graph's inputs and outputs must be the manifest's, by name, shape and dtype."""
    dtypes = {"tensor(float)": "float32", "tensor(uint8)": "uint8", "tensor(int64)": "int64"}
    for kind, nodes in (("inputs", session.get_inputs()), ("outputs", session.get_outputs())):
        actual = [{"name": n.name, "shape": [d if isinstance(d, int) else "batch" for d in n.shape],
                   "dtype": dtypes.get(n.type, n.type)} for n in nodes]
        if actual != spec[kind]:
            raise PilotError(f"{what}: the graph's {kind} {actual} are not the manifest's {spec[kind]}")


class Pilot:
    """`Pilot.from_dir(DIR)`, then per flight `reset(state, t)` and per control step
    `act(rgb, state, query, t) -> command`. One flight at a time; one per vehicle."""

    def __init__(self, folder: Path, manifest: dict, *, threads: int | None = 1, providers=None) -> None:
        self.folder = Path(folder)
        self.manifest = manifest
        try:
            self._configure(manifest)
        except (KeyError, TypeError, ValueError) as e:
            if isinstance(e, PilotError):
                raise
            raise PilotError(f"{self.folder / layout.MANIFEST}: incomplete or malformed manifest ({type(e).__name__}: {e})") from e
        seg, pol = manifest["perception"]["segmenter"], manifest["policy"]
        self._segmenter = _session(self.folder / seg["file"], threads, providers)
        self._policy = _session(self.folder / pol["file"], threads, providers)
        _check_io(self._segmenter, seg, seg["file"])
        _check_io(self._policy, pol, pol["file"])
        # The fused step graph when the export made one (the same computation in one onnxruntime
        # call); an older or int8 folder has none and flies the two graphs.
        self._step_graph = None
        if self._step_file is not None:
            self._step_graph = _session(self.folder / self._step_file, threads, providers)
            _check_io(self._step_graph, manifest["step"], self._step_file)
            self._step_outputs = [n["name"] for n in manifest["step"]["outputs"]]
        self._history = self.new_history()
        self._reset_t: float | None = None
        self._started = False
        self._last_command: np.ndarray | None = None
        self.last_heatmap: np.ndarray | None = None    # (H, W) float32, the segmenter's map of the last act()
        self.last_centroid: np.ndarray | None = None   # (4,) float32: bearing, elevation, size, confidence
        self.last_arrival: float | None = None         # arrival probability (policies with that output)

    @classmethod
    def from_dir(cls, folder, *, threads: int | None = 1, providers=None) -> "Pilot":
        """Load an exported folder. Every file's sha256 is checked against the manifest first
        (PilotIntegrityError names a changed file). `threads`: onnxruntime's intra-op threads
        (None: its default); `providers`: onnxruntime execution providers (default CPU)."""
        folder = Path(folder)
        return cls(folder, layout.load_manifest(folder, verify=True), threads=threads, providers=providers)

    def _configure(self, m: dict) -> None:
        self.width, self.height = int(m["camera"]["width"]), int(m["camera"]["height"])
        seg, pol, text = m["perception"]["segmenter"], m["policy"], m["perception"]["text"]
        listed = set(m["files"])
        self._step_file = (m.get("step") or {}).get("file")
        for name in (seg["file"], pol["file"], pol["colormap_file"], text["file"], *filter(None, [self._step_file])):
            if name not in listed:  # only the listed files are sha256-checked
                raise PilotError(f"{layout.MANIFEST} names {name!r} but does not list it under 'files'")
        self._rgb_scale = np.float32(seg["input_scale"])
        history = m["history"]
        if [tuple(f) for f in history["frame_layout"]] != [tuple(f) for f in FRAME_LAYOUT]:
            raise PilotError(f"history layout {history['frame_layout']} is not the one this runtime computes "
                             f"({[list(f) for f in FRAME_LAYOUT]})")
        self._frames = int(history["frames"])
        self._hover = np.asarray(history["start_fill"]["command"], dtype=np.float64)
        control = m["control"]
        self.control_hz = float(control["rate_hz"])
        self.period_s = float(history["start_fill"]["dt_s"])
        self._thrust_bounds = tuple(float(v) for v in control["thrust_bounds"])
        self._rate_bound = float(control["rate_bound_rad_s"])
        state = m["state"]
        self._vision_index = [int(i) for i in state["vision_state_index"]]
        self._command_index = [int(i) for i in state["command_state_index"]]
        centroid = m["centroid"]
        if list(centroid["features"]) != list(FEATURE_NAMES):
            raise PilotError(f"centroid features {centroid['features']} are not {list(FEATURE_NAMES)}")
        self._percentile = float(centroid["percentile"])
        self.centroid_conditioned = bool(pol["centroid"])
        self._centroid_inputs = [FEATURE_NAMES.index(n) for n in centroid["policy_inputs"]]
        self.image_kind = str(pol["image_kind"])
        if self.image_kind not in ("heatmap", "rgb"):
            raise PilotError(f"unknown policy image kind {self.image_kind!r}")
        self._image_scale = np.float32(pol["image_scale"])
        self.has_arrival = bool(pol["arrival"])
        self._policy_inputs = [n["name"] for n in pol["inputs"]]
        self._policy_outputs = [n["name"] for n in pol["outputs"]]
        self._lut = np.load(self.folder / pol["colormap_file"], allow_pickle=False)
        if self._lut.shape != (256, 3) or self._lut.dtype != np.uint8:
            raise PilotError(f"{pol['colormap_file']}: the colour table must be uint8 (256, 3), got "
                             f"{self._lut.dtype} {self._lut.shape}")
        with np.load(self.folder / text["file"], allow_pickle=False) as z:
            texts, vectors = [str(t) for t in z["texts"]], z["vectors"].astype(np.float32)
        self._embed_dim = int(text["dim"])
        if vectors.shape != (len(texts), self._embed_dim):
            raise PilotError(f"{text['file']}: {vectors.shape} embeddings for {len(texts)} texts of dim {text['dim']}")
        # As the training's text cache was filled: a text given twice keeps its last vector.
        self._embeddings = dict(zip(texts, vectors))
        self.queries = list(text["queries"])

    # ---- perception ------------------------------------------------------------------------
    def query_embedding(self, query: str) -> np.ndarray:
        if not isinstance(query, str) or not query.strip():
            raise PilotError(f"the query must be a non-empty string, got {query!r}")
        try:
            return self._embeddings[query]
        except KeyError:
            raise UnknownQueryError(f"no embedding for query {query!r}: the text encoder is not exported, so only "
                                    f"the shipped texts work (the scene's queries: {', '.join(self.queries)})") from None

    def _check_frames(self, rgb) -> np.ndarray:
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 4 or rgb.shape[1:] != (self.height, self.width, 3):
            raise PilotError(f"frames must be uint8 (B, {self.height}, {self.width}, 3) RGB from the training camera, "
                             f"got {rgb.dtype} {rgb.shape}")
        return rgb

    def segmenter_feeds(self, rgb, queries) -> dict:
        """The segmenter graph's inputs for frames (B, H, W, 3) uint8 and one query or B."""
        rgb = self._check_frames(rgb)
        # As training's `_to_tensor_rgb`: NHWC uint8 -> NCHW float32 / 255 (IEEE division: the same bits).
        x = np.ascontiguousarray(rgb.transpose(0, 3, 1, 2)).astype(np.float32) / self._rgb_scale
        return {"rgb": x, "query_embedding": self._query_embeddings(queries, rgb.shape[0])}

    def _query_embeddings(self, queries, batch: int) -> np.ndarray:
        queries = [queries] * batch if isinstance(queries, str) else list(queries)
        if len(queries) != batch:
            raise PilotError(f"{len(queries)} queries for {batch} frames")
        return np.stack([self.query_embedding(q) for q in queries]) if queries else np.zeros((0, self._embed_dim), np.float32)

    def heatmaps(self, rgb, queries) -> np.ndarray:
        """Segmenter maps (B, H, W) float32 in [0, 1] of frames (B, H, W, 3) uint8, one query
        for all of them or one per frame."""
        return self._segmenter.run(None, self.segmenter_feeds(rgb, queries))[0]

    def centroid_features(self, heatmaps) -> np.ndarray:
        """(B, H, W) -> (B, 4) float32: bearing, elevation, size, confidence."""
        return centroid_features_batch(heatmaps, self._percentile)

    def policy_image(self, rgb, heatmaps) -> np.ndarray:
        """The image SV-Net sees, uint8 (B, H, W, 3): turbo of the quantized heatmap, or the RGB."""
        return colorize(heatmaps, self._lut) if self.image_kind == "heatmap" else np.asarray(rgb)

    # ---- policy ----------------------------------------------------------------------------
    def forward(self, images, states, histories, centroids=None) -> tuple[np.ndarray, np.ndarray | None]:
        """SV-Net on a batch: images uint8 (B, H, W, 3), states (B, 10), histories (B, 75),
        centroids (B, 3) or None -> raw commands (B, 4) float32 (not clipped) and arrival
        logits (B,) or None."""
        feeds = self.policy_feeds(images, states, histories, centroids)
        outputs = dict(zip(self._policy_outputs, self._policy.run(None, feeds)))
        return outputs["command"], outputs.get("arrival_logit")

    def policy_feeds(self, images, states, histories, centroids=None) -> dict:
        """The policy graph's inputs for a batch (`forward`'s arguments)."""
        images = self._check_frames(images)
        b = images.shape[0]
        feeds = {"image": np.ascontiguousarray(images.transpose(0, 3, 1, 2)).astype(np.float32) / self._image_scale,
                 **self._state_feeds(states, histories, images.shape[0])}
        if self.centroid_conditioned:
            if centroids is None:
                raise PilotError("this policy is centroid-conditioned: forward() needs centroids (B, 3)")
            feeds["centroid"] = np.asarray(centroids, dtype=np.float32).reshape(b, len(self._centroid_inputs))
        return {k: feeds[k] for k in self._policy_inputs}

    def _state_feeds(self, states, histories, batch: int) -> dict:
        states = np.asarray(states, dtype=np.float64)
        if states.shape != (batch, STATE_DIM):
            raise PilotError(f"states must be ({batch}, {STATE_DIM}), got {states.shape}")
        return {"vision_state": states[:, self._vision_index].astype(np.float32),
                "command_state": states[:, self._command_index].astype(np.float32),
                "history": np.asarray(histories, dtype=np.float32).reshape(batch, -1)}

    def clamp(self, command) -> np.ndarray:
        """Clip to the input bounds: thrust in `thrust_bounds`, body rates in +-`rate_bound_rad_s`."""
        c = np.asarray(command, dtype=np.float64).copy()
        c[..., 0] = np.clip(c[..., 0], *self._thrust_bounds)
        c[..., 1:] = np.clip(c[..., 1:], -self._rate_bound, self._rate_bound)
        return c

    # ---- one flight ------------------------------------------------------------------------
    def reset(self, state, t: float = 0.0) -> None:
        """Start a flight at `state` (10: p, v, q wxyz, world z-up) at time t (s)."""
        self._history.reset(state, t)
        self._reset_t = float(t)
        self._started = False
        self._last_command = None
        self.last_heatmap = self.last_centroid = self.last_arrival = None

    def set_executed_command(self, command) -> None:
        """Record that `command`, not the pilot's, was flown since the last act() (a safety
        override): the history must hold what the vehicle did."""
        if not self._started:
            raise RuntimeError("set_executed_command called before the first act() of the flight")
        self._last_command = check_vector(command, COMMAND_DIM, "executed command")

    def history_features(self) -> np.ndarray:
        return self._history.features()

    def new_history(self) -> HistoryBuffer:
        """An empty history buffer of this policy's layout (one per flight; `act` keeps its own)."""
        return HistoryBuffer(frames=self._frames, nominal_dt=self.period_s, hover_command=self._hover)

    def step(self, rgb, states, queries, histories) -> dict:
        """One control step of B flights, without state: frames (B, H, W, 3) uint8, state
        estimates (B, 10), queries (one or B), history features (B, 75). Returns "command" (B, 4)
        float64 clipped, "raw" (B, 4) float32, "heatmap" (B, H, W), "centroid" (B, 4) and
        "arrival" (B,) probabilities or None. `act` is this with B = 1. With the export's fused
        step graph it is one onnxruntime call; otherwise the two graphs with numpy between."""
        rgb = self._check_frames(rgb)
        if self._step_graph is not None:
            feeds = {"rgb": rgb, "query_embedding": self._query_embeddings(queries, rgb.shape[0]),
                     **self._state_feeds(states, histories, rgb.shape[0])}
            outputs = dict(zip(self._step_outputs, self._step_graph.run(None, feeds)))
            raw, heat, feats, logit = (outputs["command"], outputs["heatmap"], outputs["centroid"],
                                       outputs.get("arrival_logit"))
            if not np.all(np.isfinite(heat)):
                raise PilotError("heatmaps contain non-finite values")
        else:
            heat = self.heatmaps(rgb, queries)
            feats = self.centroid_features(heat)
            raw, logit = self.forward(self.policy_image(rgb, heat), states, histories,
                                      feats[:, self._centroid_inputs] if self.centroid_conditioned else None)
        out = raw.astype(np.float64)
        if not np.all(np.isfinite(out)):
            raise FloatingPointError(f"policy produced a non-finite command {out[~np.all(np.isfinite(out), axis=1)][0]}")
        arrival = None if logit is None else 1.0 / (1.0 + np.exp(-logit.astype(np.float64)))
        return {"command": self.clamp(out), "raw": raw, "heatmap": heat, "centroid": feats, "arrival": arrival}

    def act(self, rgb, state, query: str, t: float | None = None) -> np.ndarray:
        """The command (4,) float64, clipped: [collective thrust in [0, 1], body rates rad/s].
        rgb (H, W, 3) uint8 from the training camera, state (10,) the estimate at time t (s);
        t None: one control period after the last step (the reset time at the first)."""
        if self._reset_t is None:
            raise RuntimeError("Pilot.act called before reset(state)")
        state = check_vector(state, STATE_DIM, "state")
        rgb = self._check_frames(np.asarray(rgb)[None])
        self.query_embedding(query)  # bad input is refused before the history moves on
        if not self._started:
            t = self._reset_t if t is None else float(t)
            if t != self._reset_t:
                raise PilotError(f"the first act() of a flight must be at the reset time {self._reset_t}, got t={t}")
            self._history.reset(state, t)  # the first observation is the state the flight was reset to
            self._started = True
        else:
            t = self._history.last_t + self.period_s if t is None else float(t)
            self._history.push(t, state, self._last_command)
        out = self.step(rgb, state[None], query, self._history.features()[None])
        self.last_heatmap, self.last_centroid = out["heatmap"][0], out["centroid"][0]
        self.last_arrival = None if out["arrival"] is None else float(out["arrival"][0])
        command = out["command"][0]
        self._last_command = command
        return command
