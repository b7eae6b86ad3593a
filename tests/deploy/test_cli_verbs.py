"""`singer export-policy` and `singer fly --pilot` on a tiny pipeline: trained weights, exported
from the store, against the torch code a flight runs."""

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from deploy_helpers import singer
from singer.deploy import Pilot
from singer.learn.evaluation import EPISODE_COLUMNS

TINY = ("profile=tiny", "executor.workers=1")


@pytest.fixture(scope="module")
def tiny(tiny_bc, tmp_path_factory):
    """(project, store, pilot folder): a tiny run up to bc@centroid's evaluation (a copy of the
    shared tiny run's store, which has everything up to the policies), and its export."""
    project, shared = tiny_bc
    store = tmp_path_factory.mktemp("store") / "store"
    shutil.copytree(shared, store, symlinks=True)
    run = singer(project, store, "run", "eval_bc@centroid", *TINY)
    assert run.returncode == 0, run.stderr[-4000:]
    pilot = tmp_path_factory.mktemp("export") / "pilot"
    proc = singer(project, store, "export-policy", "bc@centroid", str(pilot), *TINY)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "segmenter  segmenter.onnx  dynamo exporter, opset 18" in proc.stdout
    return project, store, pilot


def _show(project, store, target):
    proc = singer(project, store, "show", target, "--json", *TINY)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


def test_export_ships_what_the_flights_load(tiny):
    project, store, pilot = tiny
    manifest = json.loads((pilot / "manifest.json").read_text())
    policy, segmenter = _show(project, store, "bc@centroid"), _show(project, store, "perception_train")
    source = manifest["source"]
    assert source["stage"] == "bc@centroid" and source["key"] == policy["key"]
    assert source["segmenter_key"] == segmenter["key"] and source["eval_backend"] == "learned"
    in_store = {e["target"]: e["hash"] for e in policy["outputs"] + segmenter["outputs"]}
    assert source["artifacts"] == {name: in_store[name] for name in (
        "bc@centroid.weights", "bc@centroid.config", "perception_train.weights", "perception_train.config",
        "perception_train.embeddings")}
    # the store's hashes are sha256s of the bytes: the shipped embeddings are perception_train's own file
    assert manifest["files"]["text_embeddings.npz"]["sha256"] == source["artifacts"]["perception_train.embeddings"]
    assert source["files"]["policy.weights"]["sha256"] == source["artifacts"]["bc@centroid.weights"]
    assert source["files"]["segmenter.weights"]["sha256"] == source["artifacts"]["perception_train.weights"]
    assert manifest["perception"]["text"]["queries"] == ["green clock", "leafblower", "boxes"]
    assert manifest["camera"]["width"] == 48 and manifest["camera"]["height"] == 32  # the tiny camera


def test_trained_pilot_equals_torch_on_frames_along_the_expert_flights(tiny, tmp_path):
    from singer.learn.branches import references_by_branch
    from singer.learn.world import load_heatmap_backend, load_policy_model, load_renderer
    from singer.perception.colormap import to_uint8, turbo
    from singer.perception.features import centroid_features_batch
    from singer.policy.runtime import PolicyRuntime

    project, store, pilot_dir = tiny
    for target in ("scene", "expert.trajectories", "perception_train", "bc@centroid"):
        proc = singer(project, store, "export", target, str(tmp_path / target.split(".")[0]), *TINY)
        assert proc.returncode == 0, proc.stderr
    scene, seg, pol = tmp_path / "scene", tmp_path / "perception_train", tmp_path / "bc@centroid"
    ply, meta = str(scene / "scene.ply"), str(scene / "scene.yaml")
    renderer = load_renderer(ply, meta, 48, 32)
    backend = load_heatmap_backend("learned", ply, meta, str(seg / "segmenter.safetensors"), str(seg / "segmenter.json"),
                                   None, str(seg / "text_embeddings.npz"))
    runtime = PolicyRuntime(load_policy_model(str(pol / "policy.safetensors"), str(pol / "policy.json")))
    pilot = Pilot.from_dir(pilot_dir)
    worst = {"heatmap": 0.0, "levels": 0, "centroid": 0.0, "command": 0.0}
    frames = swaps = 0
    for _, (_, query, ref) in sorted(references_by_branch(tmp_path / "expert", "train").items()):
        batch = renderer.render_states(ref.x, labels=False)
        rgb = np.clip(np.rint(batch.rgb * 255.0), 0, 255).astype(np.uint8)
        heat_torch = backend.heatmaps_rows(rgb, None, [query] * len(rgb))
        heat_onnx = pilot.heatmaps(rgb, query)
        feats_torch = centroid_features_batch(heat_torch)
        feats_diff = np.abs(feats_torch - pilot.centroid_features(heat_onnx)).max(axis=1)
        same_mask = np.array([np.array_equal(a > np.percentile(a.astype(np.float64), 75), b > np.percentile(b.astype(np.float64), 75))
                              for a, b in zip(heat_torch, heat_onnx)])
        swaps += int((~same_mask).sum())
        worst["heatmap"] = max(worst["heatmap"], float(np.abs(heat_torch - heat_onnx).max()))
        worst["levels"] = max(worst["levels"], int(np.abs(to_uint8(heat_torch).astype(int) - to_uint8(heat_onnx).astype(int)).max()))
        worst["centroid"] = max(worst["centroid"], float(feats_diff[same_mask].max(initial=0.0)))
        runtime.reset(ref.x[0], ref.t[0])
        pilot.reset(ref.x[0], ref.t[0])
        for k in range(len(ref.t)):
            if k:  # both histories hold what the expert flew, so each step sees the same observations
                runtime.set_executed_command(ref.u[k - 1])
                pilot.set_executed_command(ref.u[k - 1])
            ct = runtime.act(turbo(heat_torch[k]), ref.x[k], feats_torch[k, :3], ref.t[k])
            co = pilot.act(rgb[k], ref.x[k], query, ref.t[k])
            np.testing.assert_array_equal(runtime.history_features(), pilot.history_features())
            worst["command"] = max(worst["command"], float(np.abs(ct - co).max()))
        frames += len(ref.t)
    print(f"\ntrained tiny bc@centroid, {frames} expert frames ({swaps} with a swap at P75): "
          + ", ".join(f"{k} {v:.3g}" for k, v in worst.items()))
    assert frames > 300
    assert worst["heatmap"] < 1e-5 and worst["levels"] <= 1 and worst["centroid"] < 1e-5
    assert worst["command"] < 1e-4


def test_fly_pairs_the_pilots_outcomes_with_the_torch_evaluation(tiny, tmp_path):
    project, store, pilot = tiny
    out = tmp_path / "episodes.parquet"
    proc = singer(project, store, "fly", "--pilot", str(pilot), "--out", str(out), *TINY)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "paired with eval_bc@centroid" in proc.stdout
    table = pq.read_table(out)
    assert set(EPISODE_COLUMNS) | {"runtime", "torch_outcome"} == set(table.column_names)
    rows = table.to_pylist()
    assert len(rows) == 3 and {r["regime"] for r in rows} == {"seen"} and {r["runtime"] for r in rows} == {"onnx"}
    torch_rows = [r for r in pq.read_table(_episodes(project, store, tmp_path)).to_pylist() if r["regime"] == "seen"]
    for ours, theirs in zip(rows, torch_rows):
        assert (ours["branch_id"], ours["query"]) == (theirs["branch_id"], theirs["query"])
        assert ours["torch_outcome"] == theirs["outcome"]
        # rounding-level differences in the commands: the same flights
        assert ours["outcome"] == theirs["outcome"] and ours["steps"] == theirs["steps"]
        np.testing.assert_allclose(ours["traj_pos_m"], theirs["traj_pos_m"], atol=1e-3)
    assert "same outcome 3/3" in proc.stdout


def test_int8_export_calibrates_on_the_runs_frames_and_flies(tiny, tmp_path):
    project, store, _ = tiny
    pilot = tmp_path / "int8"
    proc = singer(project, store, "export-policy", "bc@centroid", str(pilot), "--int8", "--calibration-frames", "32",
                  *TINY)
    assert proc.returncode == 0, proc.stderr[-4000:]
    q = json.loads((pilot / "manifest.json").read_text())["quantization"]
    augment = _show(project, store, "augment")
    assert q["calibration"]["augment_key"] == augment["key"] and q["calibration"]["frames"] == 32
    assert f"32 calibration frames of augment (key {augment['key'][:12]})" in proc.stdout
    assert Pilot.from_dir(pilot).queries == ["green clock", "leafblower", "boxes"]
    out = tmp_path / "episodes.parquet"
    proc = singer(project, store, "fly", "--pilot", str(pilot), "--out", str(out), *TINY)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "paired with eval_bc@centroid" in proc.stdout and "exact McNemar p = " in proc.stdout
    assert pq.read_table(out).num_rows == 3
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no scratch folder left


def _episodes(project, store, tmp_path):
    path = tmp_path / "torch_episodes.parquet"
    proc = singer(project, store, "export", "eval_bc@centroid.episodes", str(path), *TINY)
    assert proc.returncode == 0, proc.stderr
    return path


def test_bad_input_exits_2_with_one_line(tiny, tmp_path):
    project, store, pilot = tiny
    cases = [
        (("export-policy", "nosuch@x", str(tmp_path / "a")), "unknown stage 'nosuch@x'"),
        (("export-policy", "bc@centroid", str(pilot)), "exists and is not an empty folder"),
        (("export-policy", "scene", str(tmp_path / "b")), "scene is not a policy stage's run"),
        (("export-policy", "dagger@centroid", str(tmp_path / "c")), "dagger@centroid was not computed for this config"),
        (("fly", "--pilot", str(tmp_path / "none"), "--out", str(tmp_path / "x.parquet")), "is not a folder"),
        (("export-policy", "bc@centroid", str(tmp_path / "d"), "--int8", "--calibration-frames", "0"),
         "--calibration-frames must be at least 1, got 0"),
    ]
    tampered = tmp_path / "tampered"
    shutil.copytree(pilot, tampered)
    with open(tampered / "segmenter.onnx", "r+b") as f:
        f.seek(1000)
        byte = f.read(1)
        f.seek(1000)
        f.write(bytes([byte[0] ^ 0xFF]))
    cases.append((("fly", "--pilot", str(tampered), "--out", str(tmp_path / "y.parquet")),
                  "segmenter.onnx does not match the manifest"))
    for args, message in cases:
        proc = singer(project, store, *args, *TINY)
        assert proc.returncode == 2, (args, proc.stderr[-2000:])
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and message in lines[0], (args, proc.stderr)
    assert not any((tmp_path / n).exists() for n in ("a", "b", "c", "x.parquet", "y.parquet"))
