"""singer.deploy runs on numpy and onnxruntime alone: loading and flying a pilot imports no torch."""

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

PROBE = """
import json, sys
import numpy as np
from singer.deploy import Pilot
pilot = Pilot.from_dir(sys.argv[1])
state = np.zeros(10); state[2] = 1.0; state[6] = 1.0
pilot.reset(state)
rgb = np.random.default_rng(0).integers(0, 256, (pilot.height, pilot.width, 3), dtype=np.uint8)
command = [pilot.act(rgb, state, "green clock").tolist() for _ in range(3)][-1]
heavy = ("torch", "cv2", "numba", "transformers", "sentence_transformers", "safetensors", "onnx", "scipy")
loaded = sorted(m for m in sys.modules if m.split(".")[0] in heavy
                or (m.startswith("singer.") and not m.startswith("singer.deploy")))
print(json.dumps({"loaded": loaded, "command": command, "onnxruntime": "onnxruntime" in sys.modules}))
"""


def test_flying_a_pilot_imports_no_torch(random_pilot):
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run([sys.executable, "-c", PROBE, str(random_pilot[0])], capture_output=True, text=True,
                          env=env, cwd=random_pilot[0], timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out["loaded"] == []
    assert out["onnxruntime"] and len(out["command"]) == 4
