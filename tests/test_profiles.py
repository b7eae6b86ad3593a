"""The profiles set the scales the issues name; the paper profile carries the paper's counts."""

import json
import os
import subprocess
import sys
from pathlib import Path

from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]


def composed(profile: str):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base=None):
        return compose(config_name="config", overrides=[f"profile={profile}"])


def test_paper_profile_has_the_papers_counts():
    cfg = composed("paper")
    assert cfg.expert.nbranches == 110 and cfg.augment.reps == 4          # 330 trajectories, x4 reps
    assert cfg.bc.epochs == 150 and cfg.bc.lr == 1e-4 and cfg.bc.batch_size == 64
    assert cfg.dagger.rounds == 12 and cfg.dagger.epochs == 10 and cfg.dagger.lr == 2e-5
    assert cfg.evaluate.seen_per_object == 50 and cfg.evaluate.unseen_per_object == 11
    assert cfg.expert.unseen_per_object == 11
    assert cfg.iql.steps_full == 100_000 and cfg.iql.steps_head == 10_000
    assert cfg.iql.expectile == 0.9 and cfg.iql.temperature == 0.1
    assert cfg.failures.max_hard == 17
    assert cfg.expert.mpc.horizon == 40


def test_profiles_scale_down_in_order():
    tiny, small, paper = (composed(p) for p in ("tiny", "small", "paper"))
    for path in ("expert.nbranches", "dagger.rounds", "bc.epochs", "evaluate.seen_per_object", "iql.steps_full"):
        got = []
        for c in (tiny, small, paper):
            node = c
            for part in path.split("."):
                node = node[part]
            got.append(node)
        assert got[0] <= got[1] <= got[2], (path, got)


def test_status_shows_the_paper_plan(tmp_path):
    env = {**os.environ, "SINGER_STORE": str(tmp_path / "store")}
    proc = subprocess.run([sys.executable, "-m", "singer", "--project", str(ROOT), "status", "profile=paper", "--json"],
                          capture_output=True, text=True, env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    states = {row["stage"]: row["state"] for row in json.loads(proc.stdout)}
    assert set(states) >= {"scene", "expert", "augment", "bc@plain", "dagger@centroid", "iql@head", "evaluate", "report"}
    assert all(state == "never-run" for state in states.values())
