"""Pool workers die with their parent: a `kill -9` of the run must not leave them orphaned."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

HELPER = textwrap.dedent("""
    import os, time
    from pathlib import Path

    def record_and_sleep(folder):
        Path(folder, f"{os.getpid()}.pid").write_text(str(os.getppid()))
        time.sleep(600)
        return os.getpid()
""")

PARENT = textwrap.dedent("""
    import sys
    from pathlib import Path
    from singer.pipeline.executor import ProcessExecutor
    import worker_death_helper

    if __name__ == "__main__":  # spawned workers import the main script as __mp_main__
        folder, project = sys.argv[1], sys.argv[2]
        ProcessExecutor(2, Path(project)).map(worker_death_helper.record_and_sleep, [folder, folder])
""")

DRIVER = textwrap.dedent("""
    import sys, threading

    if __name__ == "__main__":
        code = open(sys.argv[3]).read()
        # The pool is made (and its workers started) off the main thread: only the
        # getppid() watch may be used there, and it must still end the workers.
        thread = threading.Thread(target=exec, args=(code, {"__name__": "__main__"}))
        thread.start()
        thread.join()
""")


def _alive(pid: int) -> bool:
    """True while `pid` exists and is not a zombie (an orphan is reaped by init, not by us)."""
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        return state != "Z"
    except FileNotFoundError:
        return False
    except OSError:
        pass
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _wait_for(predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.1)
    return predicate()


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
@pytest.mark.parametrize("where", ["main-thread", "other-thread"])
def test_workers_exit_when_the_parent_is_killed(tmp_path, where):
    helpers = tmp_path / "helpers"
    helpers.mkdir()
    (helpers / "worker_death_helper.py").write_text(HELPER)
    (tmp_path / "parent.py").write_text(PARENT)
    (tmp_path / "driver.py").write_text(DRIVER)
    pids = tmp_path / "pids"
    pids.mkdir()
    project = tmp_path / "project"
    project.mkdir()

    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(helpers), str(REPO), env.get("PYTHONPATH", "")])
    script = ["parent.py"] if where == "main-thread" else ["driver.py"]
    args = [str(pids), str(project)] + ([str(tmp_path / "parent.py")] if where == "other-thread" else [])
    parent = subprocess.Popen([sys.executable, str(tmp_path / script[0]), *args], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    workers: list[int] = []
    try:
        started = _wait_for(lambda: len(list(pids.glob("*.pid"))) == 2 or parent.poll() is not None, 120)
        assert started and parent.poll() is None, parent.communicate()[0].decode(errors="replace")
        files = sorted(pids.glob("*.pid"))
        workers = [int(f.stem) for f in files]
        assert [int(f.read_text()) for f in files] == [parent.pid] * 2  # the run's own workers
        assert all(_alive(pid) for pid in workers)

        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=30)
        assert _wait_for(lambda: not any(_alive(pid) for pid in workers), 15), \
            f"workers {[p for p in workers if _alive(p)]} outlived their parent"
    finally:
        if parent.poll() is None:
            parent.kill()
            parent.wait()
        for pid in workers:  # never leave a sleeping worker behind, even when the test fails
            if _alive(pid):
                try:
                    os.kill(pid, signal.SIGKILL)
                except OSError:
                    pass
