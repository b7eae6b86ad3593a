"""The torch-free runtime of an exported pilot (`singer export-policy TARGET DIR`).

    from singer.deploy import Pilot

    pilot = Pilot.from_dir("pilot/")      # checks every file's sha256 against manifest.json
    pilot.reset(state, t=0.0)
    command = pilot.act(rgb, state, "green clock", t=0.0)   # [thrust 0..1, body rates rad/s]

numpy and onnxruntime only: importing this package imports neither torch nor the rest of
singer (the heatmap's centroid features, the history buffer and the colour map are ported
here, bit-identical to training's; tests/deploy check each against its original).
docs/deploy.md describes the folder, the manifest and what is and is not checked.
"""

from singer.deploy.errors import PilotError, PilotIntegrityError, UnknownQueryError
from singer.deploy.features import FEATURE_NAMES, centroid_features_batch
from singer.deploy.history import HistoryBuffer
from singer.deploy.manifest import FORMAT, load_manifest
from singer.deploy.pilot import Pilot

__all__ = ["FEATURE_NAMES", "FORMAT", "HistoryBuffer", "Pilot", "PilotError", "PilotIntegrityError",
           "UnknownQueryError", "centroid_features_batch", "load_manifest"]
