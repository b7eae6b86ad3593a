"""Stage wall times on the small profile: expert, augment, perception_train, heatmaps, bc.

Runs the real pipeline (`singer run bc@centroid --json`) in a throw-away store, so the
figures are what `make run` spends on those stages on this machine, and reads BC's epoch
count to report seconds per epoch.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(profile: str = "small", target: str = "bc@centroid") -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "SINGER_STORE": str(Path(tmp) / "store")}
        cmd = [sys.executable, "-m", "singer", "--project", str(ROOT), "run", target, f"profile={profile}", "--json"]
        proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=1800)
        if proc.returncode != 0:
            raise RuntimeError(f"singer run failed ({proc.returncode}): {proc.stderr[-2000:]}")
        results = json.loads(proc.stdout)
        epochs_proc = subprocess.run(
            [sys.executable, "-m", "singer", "--project", str(ROOT), "show", target, f"profile={profile}", "--json"],
            capture_output=True, text=True, env=env, timeout=300)
        summary = json.loads(epochs_proc.stdout).get("summary", {}) if epochs_proc.returncode == 0 else {}
    seconds = {r["stage"]: round(float(r["seconds"]), 2) for r in results}
    out = {"profile": profile, "stage_seconds": seconds}
    if summary.get("epochs"):
        # The stage also trains the (cheap, image-free) history net first: an upper bound.
        out["bc_seconds_per_epoch_at_most"] = round(seconds.get(target, 0.0) / summary["epochs"], 2)
        out["bc_epochs"] = summary["epochs"]
        out["bc_peak_rss_mb"] = summary.get("peak_rss_mb")
    for name in ("expert", "augment", "perception_train", "heatmaps"):
        if name in seconds:
            out[f"{name}_s"] = seconds[name]
    return out
