"""The `singer` command line (also `python -m singer`).

    singer run [STAGE ...] [OVERRIDE ...] [--json] [--force STAGE] [--dry-run] [-m]
    singer status [STAGE ...] [OVERRIDE ...] [--json]
    singer lineage TARGET [OVERRIDE ...] [--latest | --key KEY] [--json | --dot]
    singer show TARGET [OVERRIDE ...] [--latest | --key KEY] [--json]
    singer reproduce STAGE [OVERRIDE ...] [--latest | --key KEY] [--keep] [--json]
    singer verify [--json] [--remote [--sample N] [OVERRIDE ...]]
    singer gc [--dry-run] [--keep N] [--json] [--remote [--grace S] [OVERRIDE ...]]
    singer push [TARGET ...] [OVERRIDE ...] [--no-substeps] [--json]   (to store.remote)
    singer pull [TARGET ...] [OVERRIDE ...] [--no-substeps] [--json]
    singer export TARGET PATH [OVERRIDE ...] [--latest | --key KEY]
    singer export-policy TARGET DIR [OVERRIDE ...] [--latest | --key KEY] [--int8]   (ONNX + manifest, docs/deploy.md)
    singer fly --pilot DIR --out PATH [OVERRIDE ...] [--batch-size N]   (the seen starts, flown with the export)
    singer study [NAME] [OVERRIDE ...] [--members A,B] [--publish DIR] [--json]   (conf/study/NAME.yaml, default "default")
    singer scene check [OVERRIDE ...] [--out DIR]   (is the task possible in this scene? map and views as PNGs)
    singer render ...            (delegates to singer.sim.render_cli.main)

`--project DIR` (default: the current directory) works before or after the verb. An argument
with `=` (or starting with `~`) is a Hydra override; anything else is a stage target.
Exit codes: 0 success, 1 a stage failed (or verify found corruption, or reproduce found
different bytes), 2 bad input.

lineage, show, export and reproduce read the run of the config the overrides compose: bad
overrides exit 2 as in `run`, and so does a stage not computed for that config (the message
names the `singer run` that computes it). `--latest` takes the stage's newest run instead,
`--key KEY` (a key or unique prefix) one of its runs; stderr then names the run and what
differs from the composed config. A hash TARGET names one object or run, without overrides.

Importing this module imports no heavy library: Hydra only when a config must be composed,
pyarrow/mcap only in `show`.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path

from singer.pipeline.errors import PipelineError


def _split(items: list[str]) -> tuple[list[str], list[str]]:
    targets, overrides = [], []
    for item in items:
        (overrides if ("=" in item or item.startswith("~")) else targets).append(item)
    return targets, overrides


def _project(args) -> str:
    return str(Path(getattr(args, "project", None) or os.getcwd()).resolve())


# ---- run ---------------------------------------------------------------------------------
def cmd_run(args) -> int:
    from singer.pipeline.config import expand_sweep
    from singer.pipeline.engine import Project, Runner, assess, exit_code

    targets, overrides = _split(args.items)
    force = [f for group in (args.force or []) for f in group.split(",") if f]
    members = expand_sweep(overrides) if args.multirun else [overrides]
    # Every member's config is composed and checked before the first one runs, so a bad value
    # late in a sweep exits 2 up front instead of after the earlier members have trained.
    projects = [Project(_project(args), member) for member in members]
    everything: list[dict] = []
    code = 0
    for index, (member, project) in enumerate(zip(members, projects)):
        if args.multirun and not args.json:
            print(f"== sweep {index + 1}/{len(members)}: {' '.join(member) or '(no overrides)'}", flush=True)
        if args.dry_run:
            spec = project.spec
            names = spec.resolve_targets(targets) if targets else list(spec.stages)
            forced = set(spec.resolve_targets(force)) if force else set()
            wanted = list(dict.fromkeys(names + sorted(forced)))
            project.check_run_targets(spec.ancestors(wanted))  # as a real run would, before anything
            rows = assess(project, wanted, forced)
            project.close()
            for row in rows:
                status = {"fresh": "cached", "remote": "cached (remote)"}.get(row.state, "would-run")
                entry = {"stage": row.stage, "status": status, "seconds": 0.0, "key": row.key, "reasons": row.reasons}
                if args.multirun:
                    entry["overrides"] = member
                everything.append(entry)
                if not args.json:
                    why = "; ".join(row.reasons) if row.reasons else ("never run" if row.state == "never-run" else "")
                    print(f"{row.stage}  {status}" + (f"  ({why})" if why else ""), flush=True)
            for name, why in spec.skipped.items():
                entry = {"stage": name, "status": "left-out", "seconds": 0.0, "key": None, "reasons": [why]}
                if args.multirun:
                    entry["overrides"] = member
                everything.append(entry)
                if not args.json:
                    print(f"{name}  left-out  ({why})", flush=True)
            continue
        echo = (lambda line: None) if args.json else None
        results = Runner(project, echo=echo).run(targets or None, force or None)
        for result in results:
            entry = result.as_json()
            if args.multirun:
                entry["overrides"] = member
            everything.append(entry)
        code = max(code, exit_code(results), key=lambda c: (c == 2, c))
    if args.json:
        print(json.dumps(everything, indent=1))
    return code


# ---- study -------------------------------------------------------------------------------
def cmd_study(args) -> int:
    from singer.pipeline.study import run_study

    names, overrides = _split(args.items)
    if len(names) > 1:
        raise PipelineError(f"expected at most one study NAME, got {names}")
    echo = (lambda line: None) if args.json else (lambda line: print(line, flush=True))
    only = [m for group in (args.members or []) for m in group.split(",") if m]
    import shlex

    typed = list(getattr(args, "argv", None) or ["study", *args.items])
    for i, word in enumerate(typed):  # the project is where it publishes: its path is no part of the recipe
        if word == "--project" and i + 1 < len(typed):
            del typed[i:i + 2]
            break
        if word.startswith("--project="):
            del typed[i]
            break
    command = "singer " + shlex.join(typed)
    result = run_study(_project(args), names[0] if names else "default", overrides, echo=echo, only=only or None,
                       publish_to=args.publish, command=command)
    if args.json:
        print(json.dumps({"study": result.name, "status": result.status, "key": result.key,
                          "members": result.members, "outputs": result.outputs,
                          "seconds": round(result.seconds, 3)}, indent=1))
    if result.status == "failed":
        return 2 if result.bad_input else 1
    return 0


# ---- status ------------------------------------------------------------------------------
def cmd_status(args) -> int:
    from singer.pipeline.engine import Project, assess

    targets, overrides = _split(args.items)
    project = Project(_project(args), overrides)
    names = project.spec.resolve_targets(targets) if targets else None
    rows = assess(project, names)
    project.close()
    skipped = project.spec.skipped
    if args.json:
        print(json.dumps([{"stage": r.stage, "state": r.state, "reasons": r.reasons, "warnings": r.warnings}
                          for r in rows] + [{"stage": n, "state": "left-out", "reasons": [why], "warnings": []}
                                            for n, why in skipped.items()], indent=1))
        return 0
    width = max([len(r.stage) for r in rows] + [len(n) for n in skipped]) if rows or skipped else 0
    for row in rows:
        print(f"{row.stage.ljust(width)}  {row.state}")
        for reason in row.reasons:
            print(f"{' ' * width}    - {reason}")
        for warning in row.warnings:
            print(f"{' ' * width}    ! {warning} (engine.strict_env=true puts versions in the key)")
    for name, why in skipped.items():
        print(f"{name.ljust(width)}  left-out  ({why})")
    return 0


# ---- lineage, show, export ---------------------------------------------------------------
def _resolve(args):
    from singer.pipeline.targets import resolve

    targets, overrides = _split(args.items)
    if len(targets) != 1:
        raise PipelineError(f"expected one TARGET (a stage, stage.out or a hash), got {targets or 'none'}")
    target = resolve(_project(args), targets[0], overrides, key=args.key, latest=args.latest)
    if target.note:
        print(target.note, file=sys.stderr)
    return target


def cmd_lineage(args) -> int:
    from singer.pipeline.lineage import format_dot, format_tree, lineage_tree
    from singer.pipeline.targets import find_owner

    target = _resolve(args)
    store = target.store
    record = target.record
    if record is None:
        owner = find_owner(store, target.object_hash)
        if owner is None:
            raise PipelineError(f"object {target.object_hash} is not an output of any run record (a sub-step file, or orphaned)")
        record = owner[0]
    tree = lineage_tree(store, record)
    if args.dot:
        print(format_dot(tree))
    elif args.json:
        print(json.dumps({"target": target.text, "lineage": tree}, indent=1, sort_keys=True))
    else:
        print("\n".join(format_tree(tree)))
    return 0


def cmd_show(args) -> int:
    from singer.pipeline.inspect import format_text, show_entry

    target = _resolve(args)
    entries = [show_entry(label, out, target.store.object_path(out["hash"])) for label, out in target.outputs()]
    if args.json:
        doc = {"target": target.text, "outputs": entries}
        if target.record is not None:
            doc["key"] = target.record["key"]
            doc["summary"] = target.record.get("summary", {})
        print(json.dumps(doc, indent=1, default=str))
        return 0
    if target.record is not None:
        rec = target.record
        print(f"{target.stage}  key {rec['key'][:12]}  {rec.get('status')}  {rec.get('ended')}  {rec.get('wall_s', 0):.2f}s")
        if rec.get("summary"):
            print(f"  summary: {json.dumps(rec['summary'], sort_keys=True)}")
    for entry in entries:
        print(format_text(entry))
    return 0


def cmd_export(args) -> int:
    # `export TARGET PATH OVERRIDE...` too: argparse then hands the last override over as PATH.
    words = [w for w in args.items if not ("=" in w or w.startswith("~"))]
    if ("=" in args.path or args.path.startswith("~")) and len(words) == 2:
        args.items = [w for w in args.items if w != words[1]] + [args.path]
        args.path = words[1]
    target = _resolve(args)
    outputs = target.outputs()
    dest = Path(args.path)
    if len(outputs) > 1:
        dest.mkdir(parents=True, exist_ok=True)
    for label, out in outputs:
        path = dest
        if dest.is_dir():
            path = dest / (out.get("file") or out["hash"])
        path.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(target.store.object_path(out["hash"]), path)  # a writable copy
        print(f"{label}  {out['hash'][:12]}  -> {path}")
    return 0


# ---- export-policy -----------------------------------------------------------------------
SEGMENTER_OUTS = ("weights", "config", "embeddings")


def _upstream(store, record: dict, stage: str) -> dict | None:
    """The run record of `stage` that `record` was built from, directly or through its inputs
    (breadth first): for a policy, the perception_train run of its own pipeline."""
    seen, frontier = set(), [record]
    while frontier:
        following = []
        for rec in frontier:
            for label, entry in sorted((rec.get("inputs") or {}).items()):
                key = entry.get("key")
                if not key or key in seen:
                    continue
                seen.add(key)
                upstream = store.read_record(key)
                if upstream is None:
                    continue
                if label.partition(".")[0] == stage:
                    return upstream
                following.append(upstream)
        frontier = following
    return None


def cmd_export_policy(args) -> int:
    """A policy and the segmenter its flights use, as ONNX + manifest for singer.deploy."""
    words = [w for w in args.items if not ("=" in w or w.startswith("~"))]
    if ("=" in args.dir or args.dir.startswith("~")) and len(words) == 2:  # as cmd_export: DIR before overrides
        args.items = [w for w in args.items if w != words[1]] + [args.dir]
        args.dir = words[1]
    if "=" in args.dir or args.dir.startswith("~"):
        raise PipelineError(f"export-policy takes TARGET DIR [OVERRIDE ...]; {args.dir!r} is an override, not a DIR")
    dest = Path(args.dir)
    if dest.exists() and (not dest.is_dir() or any(dest.iterdir())):
        raise PipelineError(f"{dest} exists and is not an empty folder; export-policy writes a new one")
    target = _resolve(args)
    record = target.record
    if record is None or "weights" not in record.get("outputs", {}) or "config" not in record.get("outputs", {}):
        outs = ", ".join((record or {}).get("outputs", {})) or "one object"
        raise PipelineError(f"{target.text} is not a policy stage's run (it names {outs}); "
                            f"name a policy: bc@*, dagger@* or iql@*")
    store = target.store
    policy_config = store.object_path(record["outputs"]["config"]["hash"])
    try:
        doc = json.loads(policy_config.read_text())
    except (OSError, json.JSONDecodeError) as error:
        raise PipelineError(f"{target.stage}.config is not readable JSON: {error}") from None
    if not isinstance(doc, dict) or doc.get("format") != "singer.svnet/1":
        raise PipelineError(f"{target.stage} is not a policy: its config has format {doc.get('format')!r}")
    seg = _upstream(store, record, "perception_train")
    if seg is None or not all(out in seg.get("outputs", {}) for out in SEGMENTER_OUTS):
        raise PipelineError(f"{target.stage} (key {record['key'][:12]}) was not built on a perception_train run "
                            f"in this store, so the segmenter its flights use is unknown")
    perception = (seg.get("params") or {}).get("perception") or {}
    backend = perception.get("eval_backend")
    if backend != "learned":
        raise PipelineError(f"the flights of this config use perception.eval_backend={backend}; export-policy "
                            f"ships the learned segmenter only (similarity needs the simulator's label weights)")
    camera = (seg.get("params") or {}).get("camera") or {}
    image_size = list((doc.get("config") or {}).get("image_size") or [])
    if image_size != [camera.get("width"), camera.get("height")]:
        raise PipelineError(f"{target.stage} sees {image_size} images but its segmenter was trained at "
                            f"{camera.get('width')}x{camera.get('height')}: they do not fly together")
    queries = None
    if "metrics" in seg.get("outputs", {}):
        metrics = json.loads(store.object_path(seg["outputs"]["metrics"]["hash"]).read_text())
        queries = metrics.get("queries")

    def path(rec: dict, out: str) -> Path:
        return store.object_path(rec["outputs"][out]["hash"])

    artifacts = {f"{target.stage}.{o}": record["outputs"][o]["hash"] for o in ("weights", "config")}
    artifacts.update({f"perception_train.{o}": seg["outputs"][o]["hash"] for o in SEGMENTER_OUTS})
    shown = [o for o in record.get("overrides") or [] if not o.lstrip("+~").startswith("engine.jobs=")]
    source = {"target": target.text, "stage": target.stage, "key": record["key"], "overrides": shown,
              "segmenter_key": seg["key"], "eval_backend": backend, "artifacts": artifacts}
    from singer.policy.export import ExportError, export_pilot_files

    calibration = None
    if args.calibration_frames is None:
        from singer.policy.quantize import CALIBRATION_FRAMES

        args.calibration_frames = CALIBRATION_FRAMES
    if args.int8:
        if args.calibration_frames < 1:
            raise PipelineError(f"--calibration-frames must be at least 1, got {args.calibration_frames}")
        augment = _upstream(store, record, "augment")
        if augment is None or "samples" not in augment.get("outputs", {}):
            raise PipelineError(f"{target.stage} (key {record['key'][:12]}) was not trained on an augment run in this "
                                f"store: no frames of the run to calibrate the int8 graphs on")
        calibration = (augment, store.object_path(augment["outputs"]["samples"]["hash"]))
    try:
        if calibration is None:
            manifest = export_pilot_files(dest, policy_weights=path(record, "weights"), policy_config=policy_config,
                                          segmenter_weights=path(seg, "weights"), segmenter_config=path(seg, "config"),
                                          embeddings=path(seg, "embeddings"), queries=queries, source=source)
        else:
            manifest = _export_int8(dest, calibration, args.calibration_frames, image_size,
                                    dict(policy_weights=path(record, "weights"), policy_config=policy_config,
                                         segmenter_weights=path(seg, "weights"), segmenter_config=path(seg, "config"),
                                         embeddings=path(seg, "embeddings"), queries=queries, source=source))
    except ExportError as error:
        raise PipelineError(str(error)) from None
    step = manifest.get("step") or {}
    if not step.get("file") and step.get("reason"):
        print(f"no step graph: {step['reason']}")
    parts = [("segmenter", manifest["perception"]["segmenter"]), ("policy", manifest["policy"])]
    for name, part in parts + ([("step", step)] if step.get("file") else []):
        fallback = f" (after: {'; '.join(part['exporter_notes'])})" if part["exporter_notes"] else ""
        print(f"{name}  {part['file']}  {part['exporter']} exporter, opset {part['opset']}, "
              f"probe |onnx - torch| <= {part['probe_max_abs_difference']:.2g}{fallback}")
    for name, entry in manifest["files"].items():
        print(f"{name}  {entry['sha256'][:12]}  {entry['bytes']} B")
    if "quantization" in manifest:
        q = manifest["quantization"]
        diff = q["calibration_max_abs_difference"]
        print(f"int8: {q['method']}, {q['calibration']['frames']} calibration frames of "
              f"augment (key {q['calibration']['augment_key'][:12]}); on them |int8 - fp32| <= "
              f"{diff['heatmap']:.3g} (heatmap), {diff['command_same_inputs']:.3g} (command, same inputs)")
    print(f"{target.stage} (key {record['key'][:12]}) -> {dest}/ (manifest.json)")
    return 0


def _export_int8(dest: Path, calibration: tuple, frames: int, image_size: list, export_args: dict) -> dict:
    """The fp32 export into a scratch folder beside `dest`, then its int8 quantization into
    `dest` (singer.policy.quantize), calibrated on `frames` frames of the augment run."""
    import shutil
    import tempfile

    from singer.policy.export import export_pilot_files
    from singer.policy.quantize import QuantizeError, calibration_from_samples, quantize_pilot

    augment, samples = calibration
    dest.parent.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=f".{dest.name}.fp32-", dir=dest.parent))
    try:
        export_pilot_files(scratch / "fp32", **export_args, step_graph=False)  # the int8 folder flies two graphs
        width, height = (int(v) for v in image_size)
        try:
            frames_in = calibration_from_samples(samples, width, height, frames)
            return quantize_pilot(scratch / "fp32", dest, frames_in,
                                  calibration_source={"augment_key": augment["key"], "table": "augment.samples",
                                                      "selection": "rows evenly spaced over the table's order"})
        except QuantizeError as error:
            raise PipelineError(str(error)) from None
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


# ---- fly ---------------------------------------------------------------------------------
def _paired(store, project, stage: str, manifest: dict, flown: dict) -> tuple[list | None, str]:
    """The torch evaluation's seen outcomes of the same starts, in the order of `flown`'s rows,
    and a line saying what was compared (None when the evaluation of this config did not fly
    these weights)."""
    import pyarrow.parquet as pq

    from singer.pipeline.engine import assess

    name = f"eval_{stage}"
    if name not in project.spec.stages:
        return None, f"no torch evaluation to pair with: {stage} has no {name} stage"
    row = assess(project, [name])[-1]
    if row.state != "fresh":
        return None, f"no torch evaluation to pair with: {name} is not computed for this config"
    weights = (row.record.get("inputs") or {}).get(f"{stage}.weights", {}).get("hash")
    if weights != manifest.get("source", {}).get("artifacts", {}).get(f"{stage}.weights"):
        return None, f"no torch evaluation to pair with: {name} of this config flew other weights than the pilot's"
    table = pq.read_table(store.object_path(row.record["outputs"]["episodes"]["hash"]),
                          columns=["policy", "regime", "perception", "branch_id", "query", "outcome"]).to_pylist()
    torch_rows = [r for r in table if r["policy"] == stage and r["regime"] == "seen" and r["perception"] == "learned"]
    keys = list(zip(flown["branch_id"], flown["query"]))
    if [(r["branch_id"], r["query"]) for r in torch_rows] != keys:
        return None, f"no torch evaluation to pair with: {name}'s seen starts are not these ({len(torch_rows)} rows)"
    return [r["outcome"] for r in torch_rows], f"paired with {name} (key {row.key[:12]}), start for start"


def cmd_fly(args) -> int:
    """The evaluation's seen starts flown with an exported pilot; its episodes table."""
    from singer.deploy import Pilot, PilotError
    from singer.pipeline.engine import Project

    _, overrides = _split(args.items)
    targets = [w for w in args.items if w not in overrides]
    if targets:
        raise PipelineError(f"fly takes overrides only (the pilot is --pilot DIR), got {' '.join(targets)}")
    if args.batch_size is not None and args.batch_size < 1:
        raise PipelineError(f"--batch-size must be at least 1, got {args.batch_size}")
    out = Path(args.out)
    if out.exists() and not out.is_file():
        raise PipelineError(f"--out {out} exists and is not a file")
    try:
        pilot = Pilot.from_dir(args.pilot)
    except PilotError as error:
        raise PipelineError(str(error)) from None
    manifest = pilot.manifest
    stage = str(manifest.get("source", {}).get("stage") or "pilot")
    if pilot.has_arrival:
        raise PipelineError(f"{stage} has an arrival output; fly --pilot flies policies judged from outside only "
                            f"(the declaration rule is not part of singer.deploy)")
    project = Project(_project(args), overrides)  # bad overrides exit 2 here
    try:
        cfg = project.config
        camera = cfg["camera"]
        if (int(camera["width"]), int(camera["height"])) != (pilot.width, pilot.height):
            raise PipelineError(f"the pilot sees {pilot.width}x{pilot.height} frames, this config renders "
                                f"{camera['width']}x{camera['height']}: pass the config it was trained in")
        from singer.pipeline.engine import assess

        expert = assess(project, ["expert"])[-1]
        if expert.state != "fresh":
            raise PipelineError(f"expert was not computed for this config: run `singer run expert "
                                f"{' '.join(overrides)}`".rstrip() + " first")
        flown, jobs, results = _fly_seen(project.store, cfg, expert.record, pilot, stage, manifest, args)
        torch_outcomes, note = _paired(project.store, project, stage, manifest, flown)
    finally:
        project.close()
    import pyarrow as pa
    import pyarrow.parquet as pq

    flown["runtime"] = ["onnx"] * len(jobs)
    flown["torch_outcome"] = pa.array(torch_outcomes if torch_outcomes is not None else [None] * len(jobs), pa.string())
    out.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(flown), out)
    n = len(jobs)
    success = sum(o == "success" for o in flown["outcome"])
    print(f"{stage} (onnx pilot {args.pilot}): {n} seen flights, {success} successes -> {out}")
    print(note)
    if torch_outcomes is not None and n:
        pairs = list(zip(flown["outcome"], torch_outcomes))
        both = sum(a == "success" and b == "success" for a, b in pairs)
        onnx_only = sum(a == "success" and b != "success" for a, b in pairs)
        torch_only = sum(a != "success" and b == "success" for a, b in pairs)
        same = sum(a == b for a, b in pairs)
        from singer.report.stats import mcnemar_exact

        test = mcnemar_exact([a == "success" for a, _ in pairs], [b == "success" for _, b in pairs])
        print(f"success: onnx {success}/{n}, torch {both + torch_only}/{n}; both {both}, onnx only {onnx_only}, "
              f"torch only {torch_only}, neither {n - both - onnx_only - torch_only}; same outcome {same}/{n}; "
              f"exact McNemar p = {test.p_value:.3g}")
    return 0


def _fly_seen(store, cfg: dict, expert_record: dict, pilot, stage: str, manifest: dict, args):
    """The seen jobs of the evaluation (singer.learn.evaluation.episode_jobs, the config's seed,
    starts and noise streams), flown with the pilot: (episodes columns, jobs, results)."""
    from singer.deploy.fly import fly_jobs
    from singer.learn.evaluation import EpisodeTable, episode_jobs, with_reference_lengths
    from singer.learn.branches import references_by_branch
    from singer.learn.jobs import PerceptionPaths, PolicyPaths, WorldPaths
    from singer.learn.world import load_scene

    inputs = expert_record.get("inputs") or {}
    ply, meta, field = (str(store.object_path(inputs[f"scene.{o}"]["hash"])) for o in ("ply", "meta", "field"))
    trajectories = store.object_path(expert_record["outputs"]["trajectories"]["hash"])
    ev = cfg["evaluate"]
    queries = None
    if ev.get("queries"):
        scene = load_scene(ply, meta)
        queries = {scene.target(str(q)).query for q in ev["queries"]}  # an unknown query exits 2
    base = {"world": WorldPaths(ply, meta, field), "perception": PerceptionPaths("onnx", ply, meta),
            "policy": PolicyPaths(str(Path(args.pilot) / "policy.onnx"), str(Path(args.pilot) / "manifest.json")),
            "image_size": (pilot.width, pilot.height), "sim": dict(cfg["sim"]), "augment": dict(cfg["augment"]),
            "mpc": dict(cfg["expert"]["mpc"])}
    refs = {"train": references_by_branch(trajectories, "train"), "unseen": {}}
    jobs = with_reference_lengths(episode_jobs(base, refs, int(ev["seen_per_object"]), set(), [], cfg["seed"],
                                               ("seen",), queries, 0, ev.get("seen_branches"),
                                               str(ev.get("seen_start", "perturbed"))))
    from singer.deploy import PilotError

    for query in sorted({job.query for job in jobs}):
        try:
            pilot.query_embedding(query)
        except PilotError as error:  # a pilot of another scene
            raise PipelineError(str(error)) from None
    size = int(args.batch_size or cfg["rollout"]["eval_batch_size"])
    results = fly_jobs(pilot, jobs, batch_size=size,
                       progress=lambda done, total: print(f"fly: batch {done}/{total}", file=sys.stderr, flush=True))
    table = EpisodeTable()
    table.add(stage, "learned", jobs, results)
    return table.columns(), jobs, results


# ---- reproduce ---------------------------------------------------------------------------
def cmd_reproduce(args) -> int:
    from singer.pipeline.engine import Project
    from singer.pipeline.reproduce import chosen_run, format_text, reproduce

    targets, overrides = _split(args.items)
    if len(targets) != 1:
        raise PipelineError(f"reproduce takes one stage, got {len(targets)}: {' '.join(targets) or '(none)'}")
    project = Project(_project(args), overrides)  # bad overrides exit 2 here, before anything is read
    try:
        expect = None
        if args.key is not None or args.latest:
            # Another run is recomputed under the overrides it was made with.
            project, expect, note = chosen_run(project, targets[0], key=args.key, latest=args.latest)
            if note:
                print(note, file=sys.stderr)
        result = reproduce(project, targets[0], keep=args.keep, key=expect,
                           err=(lambda line: None) if args.json else (lambda line: print(line, file=sys.stderr, flush=True)))
    finally:
        project.close()
    if args.json:
        print(json.dumps(result.to_json(), indent=1))
    else:
        print("\n".join(format_text(result)))
    return 0 if result.identical else 1


# ---- verify, gc --------------------------------------------------------------------------
def _store(args):
    from singer.store import Store

    return Store.for_project(_project(args))


def _remote(args, overrides: list[str]):
    """The project composed under `overrides` and its remote (exit 2 when none is configured)."""
    from singer.pipeline.engine import Project
    from singer.store.remote import RemoteError, from_config

    project = Project(_project(args), overrides)
    try:
        remote = from_config(project.config.get("store") or {})
    except RemoteError as error:
        raise PipelineError(str(error)) from None
    if remote is None:
        raise PipelineError("no remote: set store.remote=s3://BUCKET/PREFIX (and store.endpoint for a server "
                            "other than AWS), in conf/config.yaml or as an override")
    try:
        remote.check()
    except RemoteError as error:
        raise PipelineError(str(error)) from None
    return project, remote


def _transfer(args, verb: str) -> int:
    """`singer push` / `singer pull`: the targets' stages of the composed config (default: every
    stage), assessed against the local store and the remote, then moved."""
    from singer.pipeline.engine import assess
    from singer.store.sync import pull, push

    targets, overrides = _split(args.items)
    project, remote = _remote(args, overrides)
    names = project.spec.resolve_targets(targets) if targets else list(project.spec.stages)
    rows = [r for r in assess(project, names) if r.stage in set(names) or verb == "pull"]
    project.close()
    if verb == "push":
        missing = [r.stage for r in rows if r.state != "fresh"]
        if missing and targets:
            raise PipelineError(f"not computed for this config (run them first): {', '.join(missing)}")
        keys, absent = [r.key for r in rows if r.state == "fresh"], []
        if not keys:
            raise PipelineError("nothing to push: no stage of this config is computed (`singer run` first)")
    else:
        keys = [r.key for r in rows if r.state == "remote"]
        absent = [r.stage for r in rows if r.state not in ("fresh", "remote")]
    move = push if verb == "push" else pull
    report = move(project.store, remote, keys, substeps=not args.no_substeps,
                  echo=None if args.json else (lambda line: print(line, flush=True)))
    if args.json:
        print(json.dumps({"remote": remote.url, "records": report.records, "present": report.present,
                          "substeps": report.substeps, "blobs": report.blobs, "bytes": report.bytes,
                          "problems": report.problems, **({"not_on_remote": absent} if verb == "pull" else {})},
                         indent=1))
    else:
        for problem in report.problems:
            print(f"singer: {problem}")
        print(f"{verb}: {len(report.records)} records {'sent' if verb == 'push' else 'received'}, "
              f"{len(report.present)} already there, {report.substeps} sub-steps, {report.blobs} blobs "
              f"({report.bytes} bytes)")
        if absent:
            print(f"not on the remote for this config (a `singer run` computes them): {', '.join(absent)}")
    return 1 if report.problems else 0


def cmd_push(args) -> int:
    """Upload what the targets (default: every stage of the composed config) were built from."""
    return _transfer(args, "push")


def cmd_pull(args) -> int:
    """Download (and verify) what the targets of the composed config need from the remote."""
    return _transfer(args, "pull")


def cmd_verify(args) -> int:
    from singer.store.maintenance import verify

    if args.remote:
        return _verify_remote(args)
    if args.sample is not None:
        raise PipelineError("--sample goes with --remote")
    report = verify(_store(args))
    if args.json:
        print(json.dumps({"checked": report.checked, "corrupt": report.corrupt}, indent=1))
    else:
        for bad in report.corrupt:
            owners = ", ".join(bad["owners"]) or "no run record"
            print(f"corrupt  {bad['hash']}  ({owners})  quarantined to {bad['quarantined_to']}")
        print(f"verified {report.checked} objects: {len(report.corrupt)} corrupt")
        if report.corrupt:
            print("the next `singer run` recomputes the stages that owned them")
    return 1 if report.corrupt else 0


def _verify_remote(args) -> int:
    from singer.store.sync import verify_remote

    if args.sample is not None and args.sample < 1:
        raise PipelineError("--sample must be at least 1")
    project, remote = _remote(args, args.items)
    check = verify_remote(project.store, remote, sample=args.sample)
    if args.json:
        print(json.dumps({"remote": remote.url, "objects": check.objects, "checked": check.checked,
                          "corrupt": check.corrupt, "broken_records": check.broken_records}, indent=1))
    else:
        for digest in check.corrupt:
            print(f"corrupt  {digest}  quarantined on the remote")
        for broken in check.broken_records:
            print(f"record   {broken['key']}  ({broken['stage']}) names missing blobs: "
                  + ", ".join(d[:12] for d in broken["missing"]) + "  (never served)")
        print(f"verified {check.checked} of {check.objects} remote objects: {len(check.corrupt)} corrupt, "
              f"{len(check.broken_records)} records with missing blobs")
    return 1 if check.corrupt or check.broken_records else 0


def _gc_remote(args) -> int:
    from singer.store.sync import gc_remote

    if args.grace < 0:
        raise PipelineError("--grace must be >= 0 seconds")
    _, remote = _remote(args, args.items)
    report = gc_remote(remote, keep=args.keep, grace_s=args.grace, dry_run=args.dry_run)
    verb = "would delete" if args.dry_run else "deleted"
    if args.json:
        print(json.dumps({"remote": remote.url, "dry_run": report.dry_run, "kept_records": report.kept_records,
                          "records": report.records, "substeps": report.substeps, "objects": report.objects,
                          "bytes": report.bytes}, indent=1))
        return 0
    print(f"remote {remote.url}: kept {report.kept_records} records; {verb} {len(report.records)} records, "
          f"{len(report.substeps)} sub-steps, {len(report.objects)} objects ({report.bytes} bytes)")
    return 0


def cmd_gc(args) -> int:
    from singer.store.maintenance import gc

    if args.keep < 1:
        raise PipelineError("--keep must be at least 1")
    if args.remote:
        return _gc_remote(args)
    if args.items:
        raise PipelineError(f"overrides go with --remote (they name the remote), got {' '.join(args.items)}")
    report = gc(_store(args), keep=args.keep, dry_run=args.dry_run)
    verb = "would delete" if args.dry_run else "deleted"
    if args.json:
        print(json.dumps({
            "dry_run": report.dry_run, "kept_records": report.kept_records,
            "records": report.deleted_records, "objects": report.deleted_objects,
            "substeps": report.deleted_substeps, "bytes": report.freed_bytes,
        }, indent=1))
        return 0
    if args.dry_run:
        for key in report.deleted_records:
            print(f"record   {key}")
        for key in report.deleted_substeps:
            print(f"substep  {key}")
        for digest in report.deleted_objects:
            print(f"object   {digest}")
    print(f"kept {report.kept_records} records; {verb} {len(report.deleted_records)} records, "
          f"{len(report.deleted_substeps)} sub-steps, {len(report.deleted_objects)} objects ({report.freed_bytes} bytes)")
    return 0


# ---- render ------------------------------------------------------------------------------
def cmd_scene_check(args) -> int:
    """The scene stage (cached like any run), then `singer.sim.scene_check` on what it wrote:
    a top-down map and a sheet of views as PNGs, and exit 2 with the reasons a task is impossible."""
    from singer.pipeline.engine import Project, Runner, exit_code

    targets, overrides = _split(args.items)
    if targets != ["check"]:
        raise PipelineError(f"scene takes one verb, check, and overrides: singer scene check [OVERRIDE ...]; "
                            f"got {' '.join(targets) or 'none'}")
    project = Project(_project(args), overrides)
    try:
        results = Runner(project).run(["scene"])
        if exit_code(results) != 0:
            return exit_code(results)
        record = project.store.read_record(results[-1].key)
        cfg = project.config
        path = {o: project.store.object_path(record["outputs"][o]["hash"]) for o in ("ply", "meta", "field")}
    finally:
        project.close()
    from singer.sim import scene_check
    from singer.sim.camera import Camera
    from singer.sim.collision import DistanceField, collision_masks
    from singer.sim.ply import read_scene
    from singer.sim.render import SplatRenderer

    scene, field = read_scene(path["ply"], path["meta"]), DistanceField.load(path["field"])
    radius = float(cfg["sim"]["collision_radius_m"])
    camera = Camera.scaled(int(cfg["camera"]["width"]), int(cfg["camera"]["height"]))
    report = scene_check.check_scene(scene, field, camera, radius)
    out = Path(args.out) if args.out else Path(_project(args)) / "reports" / "scene-check"
    out.mkdir(parents=True, exist_ok=True)
    scene_check.draw_map(scene, field, radius, out / "map.png", report)
    scene_check.view_sheet(scene, SplatRenderer(scene, Camera.scaled(*scene_check.VIEW_SIZE)), out / "views.png")
    col = cfg["collision"]
    masks = collision_masks(scene, float(col["opacity_min"]), int(col["outlier_neighbors"]),
                            float(col["outlier_sigma"]))
    print(f"scene {scene.name}: {scene.num_gaussians} Gaussians; labels "
          + ", ".join(f"{k} {v}" for k, v in report.facts["labels"].items()))
    print(f"collision field from {int(masks['kept'].sum())} of them: {int((~masks['opaque']).sum())} below "
          f"collision.opacity_min {col['opacity_min']}, {int((~masks['small']).sum())} larger than "
          f"collision_max_scale_m {scene.collision_max_scale_m}, {int((~masks['inlier']).sum())} statistical "
          f"outliers (collision.outlier_neighbors {col['outlier_neighbors']}, outlier_sigma {col['outlier_sigma']})")
    for name, region in report.facts["start_regions"].items():
        seen = ", ".join(f"{q} {n}/{scene_check.GRID ** 3}" for q, n in region["targets_in_view"].items())
        print(f"start region {name}: {100 * region['blocked']:.0f} % of samples in collision; in view: {seen}")
    print(f"pictures: {out / 'map.png'}, {out / 'views.png'}")
    if report.reasons:
        print("the task is impossible in this scene:", file=sys.stderr)
        for reason in report.reasons:
            print(f"- {reason}", file=sys.stderr)
        return 2
    print("ok: every start region is free and every target is in view from each")
    return 0


def cmd_render(argv: list[str]) -> int:
    import importlib

    try:
        render_cli = importlib.import_module("singer.sim.render_cli")
    except ModuleNotFoundError as error:
        if error.name in ("singer.sim.render_cli", "singer.sim"):
            print("singer: error: `singer render` is unavailable: singer.sim.render_cli is not installed", file=sys.stderr)
            return 2
        raise
    return int(render_cli.main(argv) or 0)


# ---- parser ------------------------------------------------------------------------------
def _run_choice(p: argparse.ArgumentParser) -> None:
    """--latest / --key: the read verbs use the run of the composed config unless told otherwise."""
    group = p.add_mutually_exclusive_group()
    group.add_argument("--latest", action="store_true",
                       help="the stage's newest run, whatever config made it (stderr names it and what differs)")
    group.add_argument("--key", metavar="KEY", default=None,
                       help="the stage's run with this key (or unique key prefix)")


def build_parser() -> argparse.ArgumentParser:
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--project", metavar="DIR", default=argparse.SUPPRESS, help="project directory (default: current)")
    parser = argparse.ArgumentParser(prog="singer", description="A reproducible, cached pipeline runner.", parents=[common])
    sub = parser.add_subparsers(dest="verb", required=True, metavar="VERB")

    p = sub.add_parser("run", parents=[common], help="run stages (all by default), skipping cached ones")
    p.add_argument("items", nargs="*", metavar="STAGE|OVERRIDE")
    p.add_argument("--json", action="store_true", help="print a JSON list of {stage, status, seconds, key}")
    p.add_argument("--force", action="append", metavar="STAGE", help="re-run STAGE even if cached (repeatable)")
    p.add_argument("--dry-run", action="store_true", help="say what would run and why; run nothing")
    p.add_argument("-m", "--multirun", action="store_true", help="Hydra sweep: a=1,2 b=x,y runs every combination")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("status", parents=[common], help="each stage: fresh, stale (and why) or never-run")
    p.add_argument("items", nargs="*", metavar="STAGE|OVERRIDE")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("lineage", parents=[common], help="where an artifact came from")
    p.add_argument("items", nargs="+", metavar="TARGET|OVERRIDE")
    _run_choice(p)
    group = p.add_mutually_exclusive_group()
    group.add_argument("--json", action="store_true")
    group.add_argument("--dot", action="store_true")
    p.set_defaults(func=cmd_lineage)

    p = sub.add_parser("show", parents=[common], help="an artifact's summary")
    p.add_argument("items", nargs="+", metavar="TARGET|OVERRIDE")
    _run_choice(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_show)

    p = sub.add_parser("reproduce", parents=[common],
                       help="recompute a cached stage (sub-steps too) in a scratch store; compare the bytes")
    p.add_argument("items", nargs="+", metavar="STAGE|OVERRIDE")
    _run_choice(p)
    p.add_argument("--keep", action="store_true", help="keep the scratch store with the recomputed outputs")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_reproduce)

    p = sub.add_parser("verify", parents=[common], help="re-hash every object; quarantine corrupt ones")
    p.add_argument("items", nargs="*", metavar="OVERRIDE", help="with --remote: overrides naming the remote")
    p.add_argument("--remote", action="store_true", help="the remote's objects (store.remote) instead of the local ones")
    p.add_argument("--sample", type=int, default=None, metavar="N", help="with --remote: re-hash N random objects")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_verify)

    p = sub.add_parser("gc", parents=[common], help="delete what no kept run record references")
    p.add_argument("items", nargs="*", metavar="OVERRIDE", help="with --remote: overrides naming the remote")
    p.add_argument("--dry-run", action="store_true", help="list what would be deleted")
    p.add_argument("--keep", type=int, default=3, help="configurations kept per stage (default 3)")
    p.add_argument("--remote", action="store_true",
                   help="the remote's store: keep what the newest --keep keys of every remote ref need")
    p.add_argument("--grace", type=float, default=86400.0, metavar="S",
                   help="with --remote: keep anything younger than S seconds (a push in flight; default 1 day)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_gc)

    for verb, helptext, func in (("push", "upload what the targets were built from to store.remote", cmd_push),
                                 ("pull", "download (and verify) what the targets need from store.remote", cmd_pull)):
        p = sub.add_parser(verb, parents=[common], help=helptext)
        p.add_argument("items", nargs="*", metavar="STAGE|OVERRIDE")
        p.add_argument("--no-substeps", action="store_true", help="records and outputs only, not the sub-steps")
        p.add_argument("--json", action="store_true")
        p.set_defaults(func=func)

    p = sub.add_parser("export", parents=[common], help="copy an artifact out of the store")
    p.add_argument("items", nargs="+", metavar="TARGET|OVERRIDE")
    p.add_argument("path", metavar="PATH")
    _run_choice(p)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("export-policy", parents=[common],
                       help="a policy and its segmenter as ONNX + manifest, for singer.deploy (no torch, no store)")
    p.add_argument("items", nargs="+", metavar="TARGET|OVERRIDE")
    p.add_argument("dir", metavar="DIR")
    p.add_argument("--int8", action="store_true",
                   help="quantize both graphs to int8 (onnxruntime static quantization; docs/deploy.md has its "
                        "measured latency, size and outcomes)")
    p.add_argument("--calibration-frames", type=int, default=None, metavar="N",
                   help="frames of the run's augment samples that calibrate the int8 ranges "
                        "(default: singer.policy.quantize.CALIBRATION_FRAMES, 256)")
    _run_choice(p)
    p.set_defaults(func=cmd_export_policy)

    p = sub.add_parser("fly", parents=[common],
                       help="fly the evaluation's seen starts with an exported pilot (onnxruntime); its episodes table")
    p.add_argument("items", nargs="*", metavar="OVERRIDE")
    p.add_argument("--pilot", metavar="DIR", required=True, help="a folder written by `singer export-policy`")
    p.add_argument("--out", metavar="PATH", required=True, help="the episodes parquet to write")
    p.add_argument("--batch-size", type=int, default=None, metavar="N",
                   help="flights in lockstep (default rollout.eval_batch_size)")
    p.set_defaults(func=cmd_fly)

    p = sub.add_parser("study", parents=[common], help="run a study's members (cached), then its aggregate")
    p.add_argument("items", nargs="*", metavar="NAME|OVERRIDE")
    p.add_argument("--json", action="store_true", help="print {study, status, key, members, outputs, seconds}")
    p.add_argument("--members", action="append", metavar="A,B",
                   help="run only these members and aggregate them as the study NAME-partial (results so far)")
    p.add_argument("--publish", metavar="DIR", default=None,
                   help="also publish the report with its provenance into DIR (e.g. docs/results/NAME); "
                        "DIR's parent gets the index of the studies published there")
    p.set_defaults(func=cmd_study)

    p = sub.add_parser("scene", parents=[common],
                       help="scene check [OVERRIDE ...]: is the task possible in this scene? a map and views as PNGs")
    p.add_argument("items", nargs="+", metavar="check|OVERRIDE")
    p.add_argument("--out", metavar="DIR", default=None, help="where the PNGs go (default reports/scene-check)")
    p.set_defaults(func=cmd_scene_check)

    sub.add_parser("render", help="render views of a scene (singer.sim.render_cli)", add_help=False)
    return parser


def _parse(parser: argparse.ArgumentParser, argv: list[str], verb_at: int | None) -> argparse.Namespace:
    """Parse with the verb's own parser in intermixed mode, so flags and overrides may come in
    any order (`singer run --dry-run a=1 --force s b=2`), as in Hydra or DVC. argparse cannot
    intermix through subparsers, so the options before the verb are parsed on their own."""
    verbs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    if verb_at is None or argv[verb_at] not in verbs.choices:
        return parser.parse_args(argv)  # no or unknown verb: the top-level error or help
    # The leading options (--project) checked by the top parser, with a verb that takes no
    # arguments of its own standing in for the real one.
    namespace = parser.parse_args(argv[:verb_at] + ["render"])
    del namespace.verb
    namespace.verb = argv[verb_at]
    return verbs.choices[argv[verb_at]].parse_intermixed_args(argv[verb_at + 1:], namespace=namespace)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    verb_at = next((i for i, a in enumerate(argv) if not a.startswith("-") and (i == 0 or argv[i - 1] != "--project")), None)
    if verb_at is not None and argv[verb_at] == "render":
        return cmd_render(argv[verb_at + 1:])
    parser = build_parser()
    args = _parse(parser, argv, verb_at)
    args.argv = argv  # the command line as typed, for the provenance of what it publishes
    try:
        return args.func(args)
    except PipelineError as error:
        print(f"singer: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("singer: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `singer ... | head`
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception as error:
        if type(error).__name__ == "RemoteError":  # singer.store.remote (imported only when a remote is used)
            print(f"singer: error: {error}", file=sys.stderr)
            return 2
        raise
