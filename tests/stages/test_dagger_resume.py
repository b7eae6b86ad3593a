"""DAgger rounds are cached sub-steps: a run killed (SIGKILL) after round 1 resumes at round 2."""

import json
import signal
import subprocess
import sys
import time

from conftest_stages import run_project, singer_env


def finished_rounds(store) -> set[int]:
    rounds = set()
    for record in (store / "substeps").glob("*.json"):
        doc = json.loads(record.read_text())
        if doc.get("name") == "round" and doc.get("stage") == "dagger@plain":
            rounds.add(int(doc["identity"]["round"]))
    return rounds


def test_dagger_resumes_after_a_kill(project, tmp_path):
    store = tmp_path / "store"
    args = ["profile=tiny", "dagger.rounds=2", "executor.workers=1"]
    run_project(project, store, "run", "bc@plain", *args)
    cmd = [sys.executable, "-m", "singer", "--project", str(project), "run", "dagger@plain", *args]
    proc = subprocess.Popen(cmd, cwd=project, env=singer_env(store), stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 600
    while 1 not in finished_rounds(store) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.2)
    assert proc.poll() is None, "the run finished before it could be killed; the test needs a slower round"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert finished_rounds(store) == {1}
    rerun = run_project(project, store, "run", "dagger@plain", *args)
    assert 'sub-step round {"round":1}: cached' in rerun.stderr
    assert 'sub-step round {"round":2}: done' in rerun.stderr
    rounds = json.loads(run_project(project, store, "show", "dagger@plain", *args, "--json").stdout)
    assert rounds["summary"]["chosen_round"] in (0, 1, 2)
