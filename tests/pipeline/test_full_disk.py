"""A full disk: the stage fails with one clear line, its staging files are gone, a rerun works.

Runs on a real 4 MiB tmpfs where this process may mount one (root on Linux, as in CI); the
store lives there while the project stays on the ordinary disk.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import uuid
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def small_disk(tmp_path):
    mount = tmp_path / "disk"
    mount.mkdir()
    if not sys.platform.startswith("linux") or os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root on Linux")
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=4m", f"singer-test-{uuid.uuid4().hex[:8]}", str(mount)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def _project(root: Path, megabytes: int) -> None:
    (root / "stages").mkdir(parents=True, exist_ok=True)
    (root / "conf").mkdir(exist_ok=True)
    (root / "pipeline.yaml").write_text(textwrap.dedent("""
        stages:
          small:
            run: stages.big:small
            outs: {out: small.bin}
          big:
            run: stages.big:big
            params: [big]
            deps: [small.out]
            outs: {out: big.bin}
          after:
            run: stages.big:small
            deps: [big.out]
            outs: {out: small.bin}
    """))
    (root / "conf" / "config.yaml").write_text(f"seed: 0\nexecutor: {{kind: local, workers: 1}}\nbig: {{mb: {megabytes}}}\n")
    (root / "stages" / "__init__.py").write_text("")
    (root / "stages" / "big.py").write_text(textwrap.dedent("""
        def small(ctx):
            ctx.output("out").write_bytes(b"x" * 1000)

        def big(ctx):
            chunk = bytes(range(256)) * 4096  # 1 MiB
            with open(ctx.output("out"), "wb") as handle:
                for _ in range(int(ctx.cfg.big.mb)):
                    handle.write(chunk)
    """))


def _singer(project: Path, store: Path, *args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, SINGER_STORE=str(store), PYTHONPATH=str(REPO))
    return subprocess.run([sys.executable, "-m", "singer", "--project", str(project), *args],
                          capture_output=True, text=True, env=env, timeout=180)


def test_a_stage_that_fills_the_disk_ends_the_run_with_one_line(tmp_path, small_disk):
    project, store = tmp_path / "project", small_disk / "artifacts"
    _project(project, megabytes=8)
    proc = _singer(project, store, "run")
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = [l for l in proc.stderr.splitlines() if "no space left on device" in l]
    assert len(lines) == 1 and "stage 'big'" in lines[0], proc.stderr
    assert "small  ran" in proc.stdout and "after" not in proc.stdout  # the run stopped at big
    staging = store / "staging"
    assert not staging.exists() or os.listdir(staging) == []
    # The disk is usable again at once: a smaller output runs, and small stays cached.
    _project(project, megabytes=1)
    again = _singer(project, store, "run")
    assert again.returncode == 0, again.stderr
    assert "small  cached" in again.stdout and "big  ran" in again.stdout and "after  ran" in again.stdout
