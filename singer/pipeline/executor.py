"""Executors behind `ctx.map`: inline, a local process pool, or Ray.

* `workers == 1` (local): inline, in this process, no pool at all.
* local, `workers > 1`: a `ProcessPoolExecutor` with the *spawn* start method (torch, numba
  and OpenMP state is not fork-safe), created on the first `map` of a stage run, reused by
  that stage's later `map` calls, shut down when the stage ends. Workers get the parent's
  `sys.path`, so `stages.*` functions unpickle.
* local, workers null, in a stage the engine runs beside others (`engine.jobs` > 1): the
  stage's share of the cores, in a file the engine keeps up to date as stages start and end
  (`CORE_SHARE_ENV`): inline while the share is one core, a pool of that many workers
  while it is more (`SharedCoresExecutor`). A stage left alone takes the freed cores
  from its next item on.
* ray: `ray.init(address=...)` for an existing cluster (the project directory is shipped as
  the job's working_dir), or a local Ray with `num_cpus=workers`; one task per item. The
  item's input files (values naming a file or folder under the store or the project) travel
  by content through Ray's object store and are written to the worker's own node
  (`singer.pipeline.shipping`): no worker reads the driver's disk.

Results always come back in item order; randomness must come from the item, never from the
worker, so every executor gives the same results.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any, Callable, Iterable

from singer.pipeline.errors import PipelineError
from singer.pipeline import host
from singer.pipeline.progress import progress


def _init_worker(paths: list[str], parent_pid: int | None = None, pdeathsig: bool = True) -> None:
    for path in reversed(paths):
        if path not in sys.path:
            sys.path.insert(0, path)
    if parent_pid is not None:
        _die_with_parent(parent_pid, pdeathsig)


def _die_with_parent(parent_pid: int, pdeathsig: bool = True) -> None:
    """Make this pool worker exit when the `singer` process that started it dies.

    A parent killed with SIGKILL cannot shut its pool down, and the workers would live on,
    orphaned, until their current item ends (or forever, blocked on the call queue). On Linux
    the kernel sends us SIGKILL when the parent dies (PR_SET_PDEATHSIG); elsewhere, or where
    prctl is not at hand, a daemon thread notices the re-parenting within about a second.

    PR_SET_PDEATHSIG fires when the parent *thread* that created this process exits, not the
    whole parent process. That is fine here: with the spawn start method ProcessPoolExecutor
    starts its workers lazily from `submit`, i.e. in the thread that calls `ctx.map`, which is
    the thread running the stage; that same thread closes the pool (`ctx.close()`) before the
    stage ends, so it outlives every worker it started. As a guard, `_ensure_pool` passes
    `pdeathsig=False` when the pool is made off the main thread (whose lifetime we cannot
    vouch for), and then only the polling thread is used: `getppid()` changes only when the
    whole parent process is gone, whichever of its threads exits.
    """
    if pdeathsig and sys.platform.startswith("linux") and _set_pdeathsig():
        if os.getppid() != parent_pid:  # the parent died before prctl took effect
            os._exit(1)
        return
    _start_parent_watch(parent_pid)


def _set_pdeathsig() -> bool:
    """prctl(PR_SET_PDEATHSIG, SIGKILL) through ctypes; False where that is not possible."""
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL(None, use_errno=True)
        pr_set_pdeathsig = 1  # <linux/prctl.h>
        zero = ctypes.c_ulong(0)
        return libc.prctl(pr_set_pdeathsig, ctypes.c_ulong(int(signal.SIGKILL)), zero, zero, zero) == 0
    except (OSError, AttributeError, ValueError):
        return False


def _start_parent_watch(parent_pid: int, interval: float = 1.0) -> None:
    """A daemon thread that ends this process (os._exit) once its parent is no longer `parent_pid`."""
    import threading
    import time

    def watch() -> None:
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            time.sleep(interval)

    threading.Thread(target=watch, name="singer-parent-watch", daemon=True).start()


def _pool_made_on_main_thread() -> bool:
    import threading

    return threading.current_thread() is threading.main_thread()


def _note(error: BaseException, index: int, item: Any) -> BaseException:
    text = repr(item)
    error.add_note(f"in ctx.map item {index}: {text[:200]}")
    return error


def _call(fn: Callable, items: list, index: int) -> Any:
    """fn(items[index]) in this process, an error noting the item."""
    try:
        return fn(items[index])
    except Exception as error:
        raise _note(error, index, items[index])


_worker_seen: set[str] | None = None


def _traced_call(fn: Callable, item: Any) -> tuple[Any, list[str]]:
    """Runs in a pool worker: fn(item), and the modules this worker loaded that it has not
    reported yet, so the engine can check them against the stage's traced code closure."""
    global _worker_seen
    if _worker_seen is None:
        _worker_seen = set(sys.modules)
    result = fn(item)
    new = set(sys.modules) - _worker_seen
    _worker_seen |= new
    return result, sorted(new)


class Executor:
    kind = "base"

    def __init__(self, workers: int, project: Path):
        self.workers = max(1, int(workers))
        self.project = Path(project)
        self.loaded_modules: set[str] = set()  # modules workers loaded (for the closure check)

    def map(self, fn: Callable, items: list, desc: str | None = None, log=None) -> list:
        raise PipelineError(f"executor {self.kind} cannot map")

    def close(self) -> None:
        pass


class InlineExecutor(Executor):
    kind = "inline"

    def map(self, fn, items, desc=None, log=None):
        return [_call(fn, items, index) for index in progress(range(len(items)), total=len(items), desc=desc, log=log)]


class ProcessExecutor(Executor):
    kind = "local"

    def __init__(self, workers: int, project: Path):
        super().__init__(workers, project)
        self._pool = None

    def _ensure_pool(self):
        if self._pool is None:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            paths = [str(self.project)] + [p for p in sys.path if p]
            self._pool = ProcessPoolExecutor(
                max_workers=self.workers,
                mp_context=multiprocessing.get_context("spawn"),
                initializer=_init_worker,
                initargs=(paths, os.getpid(), _pool_made_on_main_thread()),
            )
        return self._pool

    def map(self, fn, items, desc=None, log=None):
        from concurrent.futures import as_completed

        if not items:
            return []
        pool = self._ensure_pool()
        futures = {pool.submit(_traced_call, fn, item): index for index, item in enumerate(items)}
        results: list = [None] * len(items)
        try:
            for future in progress(as_completed(futures), total=len(items), desc=desc, log=log):
                index = futures[future]
                results[index] = self._result(future, items, index)
        except BaseException:
            for future in futures:
                future.cancel()
            raise
        return results

    def _result(self, future, items, index):
        """A pool item's result; the modules its worker loaded go to `loaded_modules`."""
        try:
            result, loaded = future.result()
        except Exception as error:
            raise _note(error, index, items[index])
        self.loaded_modules.update(loaded)
        return result

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None


# The engine names, in this variable, the file that holds a child stage's share of the cores.
CORE_SHARE_ENV = "SINGER_CORE_SHARE"


def core_shares(cores: int, stages: list[str]) -> dict[str, int]:
    """`cores` split among the stages that run at once, given in the order they started: an
    even split, the remainder to the earliest, and at least one core each."""
    base, extra = divmod(int(cores), max(1, len(stages)))
    return {name: max(1, base + (1 if i < extra else 0)) for i, name in enumerate(stages)}


def write_core_share(path: str | os.PathLike, share: int) -> None:
    """Atomically (a reader never sees a half-written number)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(f"{int(share)}\n")
    os.replace(tmp, path)


def read_core_share(path: str | os.PathLike) -> int | None:
    """The share in the engine's file; None while it cannot be read (not written yet, gone)."""
    try:
        return int(Path(path).read_text().strip())
    except (OSError, ValueError):
        return None


class SharedCoresExecutor(ProcessExecutor):
    """A local pool for a stage that shares the machine with other stages. The engine splits
    the cores among the stages it runs at once and writes each stage's share to a file.
    With a share of 1, `map` runs its items here, one after another (the inline executor:
    no pool, no second process competing for the core); with a larger share it keeps that
    many items running in pool workers. The share is read again whenever an item ends, and
    every second while items run, so a stage whose companion ends takes the freed core from
    its next item on. Only the schedule changes: items never depend on where they run.
    """

    def __init__(self, workers: int, project: Path, share_file: str | os.PathLike):
        super().__init__(workers, project)
        self.share_file = Path(share_file)

    def share(self) -> int:
        value = read_core_share(self.share_file)
        return self.workers if value is None else max(1, min(self.workers, value))

    def map(self, fn, items, desc=None, log=None):
        from collections import deque
        from concurrent.futures import FIRST_COMPLETED, wait

        if not items:
            return []
        results: list = [None] * len(items)
        pending = deque(range(len(items)))
        running: dict = {}  # future -> item index

        def completions():
            while pending or running:
                for future in [f for f in running if f.done()]:
                    index = running.pop(future)
                    results[index] = self._result(future, items, index)
                    yield
                cores = self.share() if pending else 0
                if cores == 1 and not running:
                    index = pending.popleft()
                    results[index] = _call(fn, items, index)
                    yield
                    continue
                while pending and cores > 1 and len(running) < cores:
                    index = pending.popleft()
                    running[self._ensure_pool().submit(_traced_call, fn, items[index])] = index
                if running:
                    wait(list(running), timeout=1.0, return_when=FIRST_COMPLETED)

        try:
            for _ in progress(completions(), total=len(items), desc=desc, log=log):
                pass
        except BaseException:
            for future in running:
                future.cancel()
            raise
        return results


_ray_started_here = False

# Set, in the runtime env of a Ray that `RayExecutor` starts on this machine, to the project
# directory; on a cluster the project is the job's working_dir (the workers' cwd) instead.
RAY_PROJECT_ENV = "SINGER_RAY_PROJECT"
# Under the node's Ray session directory: the inputs shipped to that node's workers.
SHIPPED_DIR = "singer-inputs"

_materializer = None


def _node_scratch_dir() -> str:
    """Where this Ray worker writes shipped inputs: its node's Ray session directory (under
    the node's own temp_dir, on the node's disk), else this process's temp dir."""
    try:
        import ray

        base = ray._private.worker.global_worker.node.get_session_dir_path()
    except Exception:  # not in a Ray worker, or a Ray without that (private) accessor
        base = None
    if not base or not os.path.isdir(base):
        import tempfile

        base = tempfile.gettempdir()
    return os.path.join(base, SHIPPED_DIR)


def _materialize(item: Any) -> Any:
    """Runs on a Ray worker: the item with each shipped input written to this node's disk."""
    global _materializer
    from singer.pipeline.shipping import Materializer

    if _materializer is None:
        import ray

        _materializer = Materializer(_node_scratch_dir(), ray.get)
    return _materializer.unpack(item)


def _ray_call(module_name: str, qualname: str, item: Any) -> Any:
    """Runs on a Ray worker: import `fn` from the project (not from the worker's cwd), write
    the item's shipped inputs to this node, call fn.

    Ray puts the driver's working directory first on a worker's sys.path, which may hold
    another project's `stages/`; so the function travels by name and is imported here with
    the project first on sys.path. On a cluster the project is the job's working_dir (the
    worker's cwd); a Ray started here names it in `RAY_PROJECT_ENV`. No path of the driver's
    travels with the call.
    """
    import importlib

    root = os.environ.get(RAY_PROJECT_ENV) or ""
    if not os.path.isdir(root):
        root = os.getcwd()
    if sys.path[:1] != [root]:
        if root in sys.path:
            sys.path.remove(root)
        sys.path.insert(0, root)
    top = module_name.split(".", 1)[0]
    loaded = sys.modules.get(top)
    if loaded is not None:
        locations = [os.path.dirname(str(p)) for p in getattr(loaded, "__path__", [])]
        if locations and root not in locations:
            for name in [n for n in sys.modules if n == top or n.startswith(top + ".")]:
                del sys.modules[name]
    item = _materialize(item)
    before = set(sys.modules)  # Ray reuses workers across stages: report what this call loads
    fn: Any = importlib.import_module(module_name)
    for part in qualname.split("."):
        fn = getattr(fn, part)
    return fn(item), sorted(set(sys.modules) - before)


class RayExecutor(Executor):
    """One Ray task per item. The item's input files travel by content through Ray's object
    store (`singer.pipeline.shipping`): a value naming a file or folder under the store or
    the project becomes a placeholder, and the worker writes the bytes to its own node's disk
    and gets that path. Nothing is read from the driver's disk on a worker. The function
    travels by module and qualname; Ray retries a task whose worker or node dies."""

    kind = "ray"

    def __init__(self, workers: int, project: Path, address: str | None):
        super().__init__(workers, project)
        self.address = address
        self._remote_cache: dict = {}
        self.shipped_files = 0  # distinct contents put into the object store, all map calls
        self.shipped_bytes = 0

    def _ensure_ray(self):
        global _ray_started_here
        import ray

        if not ray.is_initialized():
            if self.address:
                runtime_env = {
                    "working_dir": str(self.project),
                    "excludes": ["artifacts/", ".venv/", ".git/", "**/__pycache__/"],
                }
                ray.init(address=self.address, runtime_env=runtime_env, include_dashboard=False, log_to_driver=True)
            else:
                pythonpath = os.pathsep.join([str(self.project)] + [p for p in sys.path if p])
                ray.init(
                    address="local",  # a Ray of its own, not one that `ray start` runs here
                    num_cpus=self.workers,
                    include_dashboard=False,
                    runtime_env={"env_vars": {"PYTHONPATH": pythonpath, RAY_PROJECT_ENV: str(self.project)}},
                    log_to_driver=True,
                )
            _ray_started_here = True
        return ray

    def roots(self) -> list[Path]:
        """The driver's folders that a worker cannot read: the project and the store."""
        from singer.store import Store

        return [self.project.absolute(), Store.for_project(self.project).root]

    def _ship(self, ray, items: list, log=None) -> list:
        from singer.pipeline.shipping import Shipper

        shipper = Shipper(self.roots(), ray.put)
        shipped = []
        for index, item in enumerate(items):
            try:
                shipped.append(shipper.pack(item))
            except Exception as error:
                raise _note(error, index, item)
        self.shipped_files += shipper.shipped_files
        self.shipped_bytes += shipper.shipped_bytes
        if log is not None and shipper.shipped_files:
            log.info("ray: shipped %d input files (%.1f MB) through the object store",
                     shipper.shipped_files, shipper.shipped_bytes / 1e6)
        if log is not None and shipper.missing:
            log.warning("ray: %d item value(s) name paths under the store or project that do not exist "
                        "(passed as they are; a worker cannot reach the driver's disk): %s",
                        len(shipper.missing), ", ".join(shipper.missing[:3]))
        return shipped

    def map(self, fn, items, desc=None, log=None):
        if not items:
            return []
        ray = self._ensure_ray()
        remote = self._remote_cache.get("call")
        if remote is None:
            remote = self._remote_cache["call"] = ray.remote(_ray_call)
        module_name, qualname = fn.__module__, fn.__qualname__
        if module_name == "__main__" or "<locals>" in qualname:
            raise PipelineError(f"ctx.map with executor=ray needs a module-level function, got {module_name}.{qualname}")
        shipped = self._ship(ray, items, log)  # holds the object refs until every task is done
        refs = [remote.remote(module_name, qualname, item) for item in shipped]
        index_of = {ref: i for i, ref in enumerate(refs)}
        pending = list(refs)

        def finished():
            nonlocal pending
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                yield from done

        results: list = [None] * len(items)
        try:
            for ref in progress(finished(), total=len(items), desc=desc, log=log):
                try:
                    results[index_of[ref]], loaded = ray.get(ref)
                    self.loaded_modules.update(loaded)
                except Exception as error:
                    index = index_of[ref]
                    cause = getattr(error, "cause", None)
                    raise _note(cause if isinstance(cause, BaseException) else error, index, items[index])
        except BaseException:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
        del shipped
        return results


def shutdown_ray() -> None:
    """Stop the Ray runtime this process started (if any)."""
    global _ray_started_here
    if _ray_started_here:
        import ray

        ray.shutdown()
        _ray_started_here = False


def make_executor(executor_cfg: dict | None, project: Path) -> Executor:
    cfg = dict(executor_cfg or {})
    kind = cfg.get("kind", "local")
    workers = cfg.get("workers")
    if workers is None:
        workers = host.available_cores()  # the affinity mask: `taskset` and containers narrow it
    if not isinstance(workers, int) or isinstance(workers, bool) or workers < 1:
        raise PipelineError(f"config: executor.workers must be a positive integer or null, got {workers!r}")
    if kind == "local":
        share_file = os.environ.get(CORE_SHARE_ENV)
        if share_file and cfg.get("workers") is None and workers > 1:
            return SharedCoresExecutor(workers, project, share_file)
        return InlineExecutor(1, project) if workers == 1 else ProcessExecutor(workers, project)
    if kind == "ray":
        return RayExecutor(workers, project, cfg.get("address"))
    raise PipelineError(f"config: executor.kind must be 'local' or 'ray', got {kind!r}")
