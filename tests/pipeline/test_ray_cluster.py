"""`ctx.map` through `RayExecutor` on a real multi-node Ray cluster on this machine: a head and
two worker nodes (`ray.cluster_utils.Cluster`), one CPU each, each node with its own temp dir
(so its own session dir, working_dir copy and shipped inputs).

The items name files under a temporary project and a temporary store (`$SINGER_STORE`): store
objects, a stage's materialized inputs, a sub-step folder, project files and folders. Checked:
the results are byte-identical to the local executors'; a map survives losing a worker node and
leaves no process behind; nothing sent to Ray names a path under the project or the store; the
workers read only their own node's copies.

One cluster serves the module; `test_map_survives_losing_a_node`, last, removes a node and
shuts the cluster down itself (run alone, it starts its own).
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

ray = pytest.importorskip("ray")

from singer.pipeline import executor as executor_module  # noqa: E402
from singer.pipeline.executor import InlineExecutor, ProcessExecutor, RayExecutor, shutdown_ray  # noqa: E402
from singer.store import Store  # noqa: E402

TOY = Path(__file__).parent / "ray_cluster_project"
pytestmark = pytest.mark.timeout(300)


# ---- the project, the store, the items ---------------------------------------------------
@pytest.fixture(scope="module")
def world(tmp_path_factory):
    base = tmp_path_factory.mktemp("raycluster")
    project = base / "project"
    shutil.copytree(TOY, project, ignore=shutil.ignore_patterns("__pycache__"))
    store_root = base / "store"
    outside = base / "outside"
    outside.mkdir()
    (outside / "shared.txt").write_text("on a shared file system\n")
    rng = np.random.default_rng(7)

    def blob(n):
        return rng.integers(0, 256, n, dtype=np.uint8).tobytes()

    store = Store(store_root)
    digests = {}
    for name, data in {"scene.ply": b"ply\n" + blob(40_000), "scene.json": json.dumps({"targets": [1, 2]}).encode(),
                       "field.npz": blob(20_000), "seg.safetensors": blob(30_000),
                       "embeddings.npz": blob(5_000)}.items():
        staging = store.new_staging_dir("put")
        (staging / name).write_bytes(data)
        digests[name] = store.put_file(staging / name)[0]
        shutil.rmtree(staging)
    # A stage's inputs as ctx.input gives them: materialized into its staging folder.
    workdir = store.new_staging_dir("stage-raytoy")
    inputs = {name: store.materialize(d, workdir / "in" / name) for name, d in digests.items()}
    # A sub-step (a DAgger round): a committed, materialized folder of the store.
    step = store.new_staging_dir("substep")
    (step / "nested" / "deeper").mkdir(parents=True)
    (step / "policy.safetensors").write_bytes(blob(25_000))
    (step / "round.json").write_text(json.dumps({"round": 1}))
    (step / "nested" / "deeper" / "notes.txt").write_text("deep\n")
    (step / "copy.bin").write_bytes(inputs["field.npz"].read_bytes())  # same bytes as a store object
    substep = store.substep_commit("ab" * 32, step, {"name": "round"})
    # Project files: a config, a folder with an empty folder in it.
    (project / "conf").mkdir()
    config = project / "conf" / "policy.json"
    config.write_text(json.dumps({"arch": "toy", "width": 8}))
    bundle = project / "data" / "bundle"
    (bundle / "empty").mkdir(parents=True)
    (bundle / "a.txt").write_text("a\n")
    (bundle / "b").mkdir()
    (bundle / "b" / "c.txt").write_text("c\n")
    twin = project / "data" / "twin.npz"  # the same bytes as field.npz, another name
    twin.write_bytes(inputs["field.npz"].read_bytes())

    from singer.learn.jobs import PerceptionPaths, PolicyJob, PolicyPaths, WorldPaths

    def job(i):
        ref_x = np.zeros((4, 10))
        ref_x[:, 6] = 1.0  # a unit quaternion
        ref_x[:, 0] = np.arange(4) * (i + 1)
        return PolicyJob(
            world=WorldPaths(ply=str(inputs["scene.ply"]), meta=str(inputs["scene.json"]), field=str(inputs["field.npz"])),
            perception=PerceptionPaths(kind="gt", ply=str(inputs["scene.ply"]), meta=str(inputs["scene.json"]),
                                       seg_weights=str(store.object_path(digests["seg.safetensors"])),
                                       seg_config=str(config), clipseg_path=str(outside),
                                       embeddings=str(inputs["embeddings.npz"])),
            policy=PolicyPaths(weights=str(substep / "policy.safetensors"), config=str(config)),
            image_size=(64, 36), sim={"dt": 0.05, "limits": {"v": 3.0}},
            augment={"pos_m": 0.5, "vel_mps": 0.2, "quat": 0.05, "mass_frac": 0.1, "thrust_frac": 0.1},
            mpc={"horizon": 10}, branch_id=i, target_id=i % 2, query="chair",
            ref_t=np.arange(4) * 0.1, ref_x=ref_x, ref_u=np.zeros((4, 4)), identity=(0, "raytest", 0, i),
            extra={"substep": Path(substep), "bundle": [bundle, "not a path"]})

    sys.path.insert(0, str(project))
    import raytoy.work as work

    items = [job(i) for i in range(3)] + [
        work.Inputs(weights=str(store.object_path(digests["seg.safetensors"])), config=config,
                    folder=str(substep), extra={"ply": str(inputs["scene.ply"]), "n": 3,
                                                "nested": [Path(inputs["embeddings.npz"]), "plain text", str(bundle)]},
                    pair=(str(inputs["field.npz"]), twin, str(substep / "copy.bin")),
                    outside=str(outside / "shared.txt")),
    ]
    # Distinct contents the items name: 5 store objects (the embeddings, field, ply, json, seg
    # weights), the sub-step's policy, round.json, notes.txt (copy.bin is field.npz's bytes), the
    # config, and the bundle's a.txt and c.txt: 11.
    distinct = 11
    old_store = os.environ.get("SINGER_STORE")
    os.environ["SINGER_STORE"] = str(store_root)
    try:
        yield SimpleNamespace(project=project, store=store_root, outside=outside, items=items, work=work,
                              distinct=distinct, base=base)
    finally:
        if old_store is None:
            os.environ.pop("SINGER_STORE", None)
        else:
            os.environ["SINGER_STORE"] = old_store
        sys.path.remove(str(project))
        for name in [n for n in sys.modules if n == "raytoy" or n.startswith("raytoy.")]:
            del sys.modules[name]


def _roots(world) -> list[bytes]:
    """Every spelling of the driver's project and store roots."""
    forms = set()
    for root in (world.project, world.store):
        forms |= {os.path.abspath(root), os.path.realpath(root)}
    return sorted(f.encode() for f in forms)


def _canonical(results) -> bytes:
    """Results as bytes that depend on their values only (pickle's memo depends on object
    identity; the results here are JSON values)."""
    return json.dumps(results, allow_nan=False).encode()


# ---- the cluster ---------------------------------------------------------------------------
def _short_dir(prefix: str) -> str:
    # Ray's unix sockets live under the temp dir: keep its path short (108 bytes at most).
    return tempfile.mkdtemp(prefix=prefix, dir="/tmp")


def _address_file() -> Path:
    from ray._common.utils import get_ray_address_file

    return Path(get_ray_address_file(None))


def _restore_address_file(before: str | None) -> None:
    """`Cluster` writes its address where `ray.init()` and `address=auto` look for the
    machine's cluster (/tmp/ray/ray_current_cluster): put back what was there, so no other
    Ray user on this machine joins the test's cluster (or loses its own)."""
    path = _address_file()
    if before is None:
        path.unlink(missing_ok=True)
    else:
        path.write_text(before)


def _start_cluster():
    from ray.cluster_utils import Cluster

    address_file = _address_file()
    before = address_file.read_text() if address_file.is_file() else None
    temp_dirs = {"head": _short_dir("sgr-head-")}
    try:
        cluster = Cluster(initialize_head=True, enable_token_auth=False,
                          head_node_args={"num_cpus": 1, "temp_dir": temp_dirs["head"]})
    finally:
        _restore_address_file(before)
    nodes = []
    try:
        for name in ("w1", "w2"):
            temp_dirs[name] = _short_dir(f"sgr-{name}-")
            nodes.append(cluster.add_node(num_cpus=1, temp_dir=temp_dirs[name]))
        cluster.wait_for_nodes()
    except BaseException:
        cluster.shutdown()
        _restore_address_file(before)
        for path in temp_dirs.values():
            shutil.rmtree(path, ignore_errors=True)
        raise
    by_node = {cluster.head_node.node_id: temp_dirs["head"], **{n.node_id: temp_dirs[w] for n, w in zip(nodes, ("w1", "w2"))}}
    return SimpleNamespace(cluster=cluster, workers=nodes, temp_dirs=temp_dirs, temp_of=by_node, down=False,
                           address_file=before)


def _stop_cluster(handle) -> None:
    if handle.down:
        return
    handle.down = True
    shutdown_ray()
    try:
        handle.cluster.shutdown()
    finally:
        _restore_address_file(handle.address_file)  # shutdown() deletes the file, whoever wrote it


@pytest.fixture(scope="module")
def cluster(world):
    handle = _start_cluster()
    try:
        yield handle
    finally:
        _stop_cluster(handle)
        for path in handle.temp_dirs.values():
            shutil.rmtree(path, ignore_errors=True)


def _ray(world, handle) -> RayExecutor:
    return RayExecutor(1, world.project, handle.cluster.address)


# ---- processes -----------------------------------------------------------------------------
def _stat(pid: int):
    """(state, start time) of a process, None when there is none."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text.rsplit(")", 1)[1].split()
    return fields[0], fields[19]


def _descendants(pid: int) -> set[int]:
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                ppid = int(Path(f"/proc/{entry}/stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry))
    found, todo = set(), [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def _mentioning(texts: list[str]) -> set[int]:
    """Processes whose command line names one of `texts` (Ray's own processes name their
    node's temp dir; its workers retitle themselves `ray::...`, so they are found otherwise)."""
    found = set()
    for entry in os.listdir("/proc"):
        if entry.isdigit() and int(entry) != os.getpid():
            try:
                cmd = Path(f"/proc/{entry}/cmdline").read_bytes().decode(errors="replace")
            except OSError:
                continue
            if any(t in cmd for t in texts):
                found.add(int(entry))
    return found


def _cluster_processes(handle) -> set[int]:
    """The cluster's processes: those naming a node's temp dir (GCS, raylets, agents), and
    everything they started (the workers)."""
    roots = _mentioning(list(handle.temp_dirs.values()))
    found = set(roots)
    for pid in roots:
        found |= _descendants(pid)
    return found


def _alive(tracked: dict[int, tuple]) -> dict[int, str]:
    """The tracked processes (pid -> (state, start time) when seen) still running."""
    left = {}
    for pid, seen in tracked.items():
        now = _stat(pid)
        if now is not None and now[1] == seen[1] and now[0] != "Z":
            try:
                left[pid] = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")[:160]
            except OSError:
                left[pid] = "?"
    return left


# ---- the walk itself, without Ray ---------------------------------------------------------
def test_pack_and_unpack_keep_every_value_and_type(tmp_path):
    """`put`/`get` here are a dict of bytes: the walk, the placeholders and the local copies."""
    import dataclasses
    from collections import namedtuple

    from singer.pipeline.shipping import Materializer, ShippedFile, ShippedTree, Shipper, ShippingError

    @dataclasses.dataclass(frozen=True)
    class Frozen:
        path: str
        paths: list
        later: str = dataclasses.field(default="", init=False)

    Pair = namedtuple("Pair", "a b")
    project = tmp_path / "project"
    (project / "dir" / "empty").mkdir(parents=True)
    (project / "dir" / "x.bin").write_bytes(b"x" * 10)
    (project / "y.bin").write_bytes(b"x" * 10)  # the same bytes as dir/x.bin
    (project / "z.txt").write_text("z")
    outside = tmp_path / "outside.txt"
    outside.write_text("o")
    frozen = Frozen(str(project / "z.txt"), [project / "y.bin", "a word", "no/such/file"])
    object.__setattr__(frozen, "later", str(project / "dir"))
    untouched = {"n": 1, "where": str(outside)}
    item = {"frozen": frozen, "pair": Pair(str(project / "dir" / "x.bin"), 2.5), "set": {str(project / "z.txt")},
            "untouched": untouched, "missing": str(project / "gone.txt")}
    blobs: dict[int, bytes] = {}

    def put(data):
        blobs[len(blobs)] = data
        return len(blobs) - 1

    shipper = Shipper([project], put)
    packed = shipper.pack(item)
    assert shipper.shipped_files == 2 and len(blobs) == 2  # x * 10 once, z once
    assert isinstance(packed["frozen"].path, ShippedFile) and isinstance(packed["frozen"].later, ShippedTree)
    assert packed["frozen"].paths[1:] == ["a word", "no/such/file"] and type(packed["pair"]) is Pair
    assert packed["untouched"] is untouched and shipper.missing == [str(project / "gone.txt")]
    sent = ray.cloudpickle.dumps(packed).replace(str(project / "gone.txt").encode(), b"")
    assert str(project).encode() not in sent and str(outside).encode() in sent

    local = Materializer(tmp_path / "worker", blobs.__getitem__).unpack(packed)
    assert type(local["frozen"]) is Frozen and type(local["pair"]) is Pair and type(local["set"]) is set
    assert type(local["frozen"].paths[0]) is type(project) and type(local["frozen"].path) is str
    assert Path(local["frozen"].path).read_text() == "z" and Path(local["frozen"].path).name == "z.txt"
    assert Path(local["frozen"].paths[0]).read_bytes() == b"x" * 10
    tree = Path(local["frozen"].later)
    assert tree.name == "dir" and (tree / "empty").is_dir() and (tree / "x.bin").read_bytes() == b"x" * 10
    assert (tree / "x.bin").stat().st_mode & 0o222 == 0  # read-only
    assert all(str(p).startswith(str(tmp_path / "worker")) for p in (local["frozen"].path, local["pair"].a, tree))
    assert local["missing"] == item["missing"] and local["untouched"] == untouched

    for whole in (project, str(project), str(project / "dir")):  # a root, a folder holding one
        with pytest.raises(ShippingError):
            Shipper([project, project / "dir" / "empty"], put).pack({"all": whole})
    assert Shipper([project], put).pack([str(tmp_path)]) == [str(tmp_path)]  # outside the roots


# ---- (a) the same bytes as the local executors ----------------------------------------------
def test_cluster_map_matches_local_executors(world, cluster):
    fn = world.work.evaluate
    inline = InlineExecutor(1, world.project).map(fn, world.items)
    pool = ProcessExecutor(2, world.project)
    try:
        local = pool.map(fn, world.items)
    finally:
        pool.close()
    on_ray = _ray(world, cluster)
    remote = on_ray.map(fn, world.items)
    assert _canonical(local) == _canonical(inline)
    assert _canonical(remote) == _canonical(inline)
    # Not vacuous: the results hold the files' real contents and the values' own types.
    job, inputs = inline[0]["inputs"], inline[-1]["inputs"]
    ply = Path(world.items[0].world.ply)
    assert job["world"]["ply"]["sha256"] == __import__("hashlib").sha256(ply.read_bytes()).hexdigest()
    assert job["extra"]["substep"]["type"] == "PosixPath" and job["world"]["ply"]["type"] == "str"
    assert [e[0] for e in inputs["extra"]["nested"][1][2]["tree"]] == ["b", "empty", "a.txt", "b/c.txt"]
    assert inline[-1]["outside_value"] == world.items[-1].outside
    assert len(inline[0]["start"][0]) == 160  # ten float64s
    # Every distinct content went to the object store once.
    assert on_ray.shipped_files == world.distinct


# ---- (c) nothing sent to Ray names the driver's disk ----------------------------------------
class _RefAsHex(pickle.Pickler):
    def persistent_id(self, obj):
        return ("ObjectRef", obj.hex()) if isinstance(obj, ray.ObjectRef) else None


def _dumps(value) -> bytes:
    import io

    buffer = io.BytesIO()
    _RefAsHex(buffer, protocol=5).dump(value)
    return buffer.getvalue()


def test_nothing_sent_names_the_drivers_disk(world, cluster, monkeypatch):
    import ray._private.serialization as serialization
    from ray.remote_function import RemoteFunction

    submitted: list[bytes] = []
    pickled: list[bytes] = []
    submit, dumps = RemoteFunction._remote, serialization.pickle.dumps

    def spy_submit(self, args=None, kwargs=None, **options):
        submitted.append(_dumps((args, kwargs, {k: v for k, v in options.items() if k != "serialized_runtime_env_info"},
                                 options.get("serialized_runtime_env_info"))))
        return submit(self, args=args, kwargs=kwargs, **options)

    def spy_dumps(obj, *args, **kwargs):  # what Ray itself writes in band, args and ray.put alike
        data = dumps(obj, *args, **kwargs)
        pickled.append(bytes(data))
        return data

    monkeypatch.setattr(RemoteFunction, "_remote", spy_submit)
    monkeypatch.setattr(serialization.pickle, "dumps", spy_dumps)
    results = _ray(world, cluster).map(world.work.evaluate, world.items)
    monkeypatch.undo()

    assert len(submitted) == len(world.items) and pickled
    roots = _roots(world)
    # The scan would see a leak: the items themselves name the roots.
    assert all(any(r in _dumps(item) for r in roots) for item in world.items)
    for blob in submitted + pickled:
        assert not [r for r in roots if r in blob], "a path of the driver's went to Ray"
    assert all(b"ShippedFile" in blob for blob in submitted)
    assert any(str(world.outside).encode() in blob for blob in submitted)  # outside the roots: as it was
    assert _canonical(results) == _canonical(InlineExecutor(1, world.project).map(world.work.evaluate, world.items))


# ---- (d) workers read their own node's copies -----------------------------------------------
def test_workers_read_their_own_nodes_copies(world, cluster):
    items = [{"inputs": item, "sleep": 0.4} for item in world.items] * 2
    seen = _ray(world, cluster).map(world.work.where, items)
    roots = [r.decode() for r in _roots(world)]
    nodes = {s["node"] for s in seen}
    assert len(nodes) >= 2 and nodes & {n.node_id for n in cluster.workers}, nodes
    for s in seen:
        own = cluster.temp_of[s["node"]]
        assert s["temp_dir"] == own  # each node has a temp dir of its own
        assert s["cwd"].startswith(own + os.sep), s["cwd"]  # the job's working_dir, copied to the node
        shipped = [p for kind, p in s["paths"] if not p.startswith(str(world.outside))]
        assert shipped and all(p.startswith(os.path.join(own, "")) for p in shipped), shipped
        assert not [p for p in s["opened"] if any(p == r or p.startswith(r + os.sep) for r in roots)], s["opened"]
        read = [p for p in s["opened"] if not p.startswith(str(world.outside)) and not p.endswith((".py", ".pyc", ".so"))]
        assert read and all(p.startswith(own + os.sep) for p in read), read
        assert any(os.sep + executor_module.SHIPPED_DIR + os.sep in p for p in read)
    digests = {s["digest"] for s in seen[: len(world.items)]}
    assert [s["digest"] for s in seen[: len(world.items)]] == [s["digest"] for s in seen[len(world.items):]]
    assert len(digests) == len(world.items)


# ---- (b) a worker node lost mid-map ------------------------------------------------------
@pytest.mark.heavy
def test_map_survives_losing_a_node(world, cluster, tmp_path):
    beacon = tmp_path / "beacon"
    beacon.mkdir()
    count = 9
    items = [{"index": i, "inputs": world.items[i % len(world.items)], "sleep": 2.0, "beacon": str(beacon)}
             for i in range(count)]
    expected = InlineExecutor(1, world.project).map(world.work.slow, [{**item, "sleep": 0, "beacon": None} for item in items])
    victim = cluster.workers[0]
    executor = _ray(world, cluster)
    tracked: dict[int, tuple] = {}

    def track(pids):
        for pid in pids:
            stat = _stat(pid)
            if stat is not None:
                tracked.setdefault(pid, stat)

    outcome: dict = {}

    def run():
        try:
            outcome["results"] = executor.map(world.work.slow, items)
        except BaseException as error:  # reported below
            outcome["error"] = error

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 120
    while not list(beacon.glob(f"*-{victim.node_id}-*.start")):
        assert time.monotonic() < deadline and thread.is_alive(), "no item started on the victim node"
        time.sleep(0.05)
    track(_cluster_processes(cluster))
    cluster.cluster.remove_node(victim)
    removed_at = time.monotonic()
    thread.join(240)
    assert not thread.is_alive(), "the map did not finish"
    assert "error" not in outcome, outcome.get("error")
    assert _canonical(outcome["results"]) == _canonical(expected)

    attempts = [json.loads(p.read_text()) | {"done": p.suffix == ".done"} for p in sorted(beacon.iterdir())]
    track(a["pid"] for a in attempts)
    cut = [a for a in attempts if a["node"] == victim.node_id and not a["done"]]
    assert cut, "the removal cut no item short"
    for a in cut:  # each item cut short ran again elsewhere, to the end
        assert any(b["index"] == a["index"] and b["done"] and b["node"] != victim.node_id for b in attempts)
    print(f"\n{len(cut)} item(s) retried; map ended {time.monotonic() - removed_at:.1f} s after the removal")

    track(_cluster_processes(cluster))
    workers = {a["pid"] for a in attempts}
    assert workers <= set(tracked) and len(tracked) > len(workers) + 3  # the workers, GCS, raylets...
    _stop_cluster(cluster)
    deadline = time.monotonic() + 20
    while _alive(tracked) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert not _alive(tracked), _alive(tracked)
    assert not _mentioning(list(cluster.temp_dirs.values()))
