"""The exported pilot folder: its file names, the manifest's format and its integrity check.

The exporter (`singer.policy.export`) writes the folder; `Pilot.from_dir` reads it. Both take
the names and layouts from here, so they cannot disagree.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from singer.deploy.errors import PilotError, PilotIntegrityError

FORMAT = "singer.pilot/1"
MANIFEST = "manifest.json"
SEGMENTER_FILE = "segmenter.onnx"
POLICY_FILE = "policy.onnx"
EMBEDDINGS_FILE = "text_embeddings.npz"
COLORMAP_FILE = "colormap.npy"
STEP_FILE = "step.onnx"  # optional: the whole control step in one graph (the manifest's "step" section)
OPSET = 18

# Graph inputs and outputs (names as in the ONNX files; "batch" is the dynamic axis).
SEGMENTER_INPUTS = ("rgb", "query_embedding")
SEGMENTER_OUTPUTS = ("heatmap",)
POLICY_INPUTS = ("image", "vision_state", "command_state", "history", "centroid")  # centroid only if conditioned
POLICY_OUTPUTS = ("command", "arrival_logit")                                       # arrival only if it has one
STEP_INPUTS = ("rgb", "query_embedding", "vision_state", "command_state", "history")
STEP_OUTPUTS = ("command", "heatmap", "centroid", "arrival_logit")                  # arrival only if it has one


def sha256_file(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def file_entry(path: str | Path) -> dict:
    path = Path(path)
    return {"sha256": sha256_file(path), "bytes": path.stat().st_size}


def load_manifest(folder: str | Path, *, verify: bool = True) -> dict:
    """The manifest of an exported pilot folder; with `verify`, every file it lists must be
    there with its sha256 (PilotIntegrityError names the first that is not)."""
    folder = Path(folder)
    path = folder / MANIFEST
    if not folder.is_dir():
        raise PilotError(f"{folder} is not a folder (an exported pilot is one: `singer export-policy`)")
    if not path.is_file():
        raise PilotError(f"{folder} has no {MANIFEST}: not an exported pilot")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise PilotError(f"{path} is not valid JSON ({e})") from e
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        got = manifest.get("format") if isinstance(manifest, dict) else type(manifest).__name__
        raise PilotError(f"{path} has format {got!r}; this runtime reads {FORMAT!r}")
    files = manifest.get("files")
    needed = {SEGMENTER_FILE, POLICY_FILE, EMBEDDINGS_FILE, COLORMAP_FILE}
    if not isinstance(files, dict) or not needed <= set(files):
        raise PilotError(f"{path}: 'files' must list {sorted(needed)}")
    if verify:
        for name, entry in sorted(files.items()):
            if Path(name).name != name:
                raise PilotError(f"{path}: file entry {name!r} is not a plain file name in the folder")
            file = folder / name
            if not file.is_file():
                raise PilotIntegrityError(f"{file} is missing (the manifest lists it)")
            actual = sha256_file(file)
            if actual != entry.get("sha256"):
                raise PilotIntegrityError(f"{file} does not match the manifest: sha256 {actual[:12]}..., "
                                          f"expected {str(entry.get('sha256'))[:12]}... (changed after the export?)")
    return manifest
