"""The CLI runner the stage tests share."""

import os
import subprocess
import sys
from pathlib import Path


def singer_env(store: Path) -> dict:
    return {**os.environ, "SINGER_STORE": str(store)}


def run_project(project: Path, store: Path, *args: str) -> subprocess.CompletedProcess:
    env = singer_env(store)
    proc = subprocess.run([sys.executable, "-m", "singer", "--project", str(project), *args], cwd=project, env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc
