"""report: the paper's tables and figures from this run, each naming the artifacts it used.

Writes report.md and the PNG figures into the store; pipeline.yaml's `publish` has the engine
copy them to `reports/latest/` after every run, cached or not, where a person opens them.
"""

from __future__ import annotations

import json
import shutil

import numpy as np

from stages.common import load_field, load_scene, read_table, world_paths

FIGURES = ("outcomes", "dagger_curve", "trajectories", "heatmaps", "failures", "bc_loss")
VERIFY_FIGURES = ("search_tracks",)
SOURCES = ("evaluate.episodes", "dagger@plain.rounds", "dagger@centroid.rounds", "bc@plain.curves",
           "bc@centroid.curves", "scene.ply", "heatmaps.heatmaps", "perception_train.metrics",
           "dagger@centroid.weights", "iql@full.weights", "iql@head.weights")


def occupancy_slice(field, altitude: float, radius: float = 0.15):
    """Top-down obstacles at flight altitude: (H, W) bool with row 0 at ymin, and its extent."""
    lo, hi = np.asarray(field.bounds[0]), np.asarray(field.bounds[1])
    step = max(float(field.voxel), 0.05)
    xs = np.arange(lo[0], hi[0] + 1e-9, step)
    ys = np.arange(lo[1], hi[1] + 1e-9, step)
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, altitude)], axis=1)
    occ = (np.asarray(field.clearance(pts)) < radius).reshape(gy.shape)
    return occ, (float(xs[0]), float(xs[-1]), float(ys[0]), float(ys[-1]))


def heatmap_examples(samples_path, heatmaps_path, width: int, height: int, count: int) -> list[dict]:
    """A few evenly spaced samples: RGB, raw heatmap and its centroid features."""
    import pyarrow.parquet as pq

    samples = pq.ParquetFile(samples_path)
    heat = pq.ParquetFile(heatmaps_path)
    n = samples.metadata.num_rows
    picks = np.linspace(0, n - 1, num=min(count, n)).astype(int) if n else []
    s_tab = samples.read(columns=["sample_id", "query", "rgb"])
    h_tab = heat.read(columns=["sample_id", "heatmap", "bearing", "elevation", "size"])
    out = []
    for i in picks:
        i = int(i)
        out.append({
            "rgb": np.frombuffer(s_tab.column("rgb")[i].as_py(), np.uint8).reshape(height, width, 3),
            "heatmap": np.frombuffer(h_tab.column("heatmap")[i].as_py(), np.uint8).reshape(height, width),
            "centroid": tuple(float(h_tab.column(c)[i].as_py()) for c in ("bearing", "elevation", "size")),
            "title": f"{s_tab.column('query')[i].as_py()} (sample {s_tab.column('sample_id')[i].as_py()})",
        })
    return out


def run(ctx):
    import pyarrow as pa

    from singer.report.figures import (plot_failure_examples, plot_heatmap_examples, plot_placeholder,
                                       plot_topdown_trajectories, sample_episodes, standard_figures)
    from singer.learn.protocols import TRACE_LISTS, protocol_definitions
    from singer.report.markdown import build_report
    from singer.report.tables import (ALL_POLICIES, REGIMES, Judgement, judged_episodes, load_episodes,
                                      outcome_breakdown, table1_seen)

    paths = world_paths(ctx)
    scene = load_scene(paths["ply"], paths["meta"])
    field = load_field(paths["field"])
    episode_table = read_table(ctx.input("evaluate.episodes"))
    all_episodes = load_episodes(episode_table)  # validated rows for the tables; figures need the trajectories too

    def paper(rows):  # the paper's tables and figures see the paper's policies and regimes only
        return [r for r in rows if r["policy"] in ALL_POLICIES and r["regime"] in REGIMES]

    # Each protocol evaluate judged under; the first is the headline of everything but Tables 1-3.
    judged = [Judgement(p.name, p.describe(), paper(judged_episodes(episode_table, p.name)),
                        inexact=episode_table.num_rows - sum(episode_table.column(f"exact@{p.name}").to_pylist()))
              for p in protocol_definitions(episode_table)]
    episodes = judged[0].rows if judged else paper(all_episodes)
    # A variant left out of the run (`engine.skip`) has no rounds or curves; its rows are absent.
    rounds = _concat([read_table(ctx.input(f"dagger@{v}.rounds")) for v in ("plain", "centroid")
                      if ctx.has_input(f"dagger@{v}.rounds")])
    curves = _concat([read_table(ctx.input(f"bc@{v}.curves")) for v in ("plain", "centroid")
                      if ctx.has_input(f"bc@{v}.curves")])
    sources = {name: _hash_of(ctx, name) for name in SOURCES if ctx.has_input(name)}

    rows1 = table1_seen(episodes)
    success = {r.keys["policy"] if isinstance(r.keys, dict) else r.keys[0]: r.summary.success.rate or 0.0 for r in rows1}
    # The policy evaluate flew again with the oracle heatmaps is its best; ties broken as there.
    oracle_flown = {r["policy"] for r in all_episodes if r["perception"] != str(ctx.cfg.perception.eval_backend)}
    best = (oracle_flown.pop() if len(oracle_flown) == 1
            else max(success, key=lambda k: success[k]) if success else "dagger@centroid")

    out_dir = ctx.output("report").parent
    figure_files = standard_figures(out_dir, breakdown=outcome_breakdown(episodes), rounds=rounds, curves=curves)
    for name, produced in figure_files.items():
        target = ctx.output(name)
        if (out_dir / produced) != target:
            shutil.move(out_dir / produced, target)
    for name in ("outcomes", "dagger_curve", "bc_loss"):
        if name not in figure_files:
            plot_placeholder(ctx.output(name), f"{name}: nothing to draw in this run (its stages were left out "
                                               f"or flew no episodes)")
    mid_altitude = float(np.mean(np.asarray(scene.bounds)[:, 2].clip(0.8, 1.6)))
    occ, extent = occupancy_slice(field, altitude=min(max(mid_altitude, 0.8), 1.6))
    targets = {t.query: list(map(float, t.centroid)) for t in scene.targets}
    plot_topdown_trajectories(ctx.output("trajectories"), occupancy=occ, extent=extent, targets=targets,
                              episodes=sample_episodes(episode_table, policy=best, regime="seen", per_outcome=4),
                              title=f"{best}: seen flights")
    failed = sample_episodes(episode_table, policy=best, outcomes=("collision", "out_of_sight", "timeout"), per_outcome=3)
    plot_failure_examples(ctx.output("failures"), occupancy=occ, extent=extent, episodes=failed, targets=targets)
    width, height = int(ctx.cfg.camera.width), int(ctx.cfg.camera.height)
    plot_heatmap_examples(ctx.output("heatmaps"), heatmap_examples(ctx.input("augment.samples"), ctx.input("heatmaps.heatmaps"),
                                                                  width, height, int(ctx.cfg.report.examples)))
    metrics = json.loads(ctx.input("perception_train.metrics").read_text())
    notes = [f"Learned segmenter (held-out): IoU {_fmt(metrics.get('iou'))} (chance {_fmt(metrics.get('iou_all_positive'))}), "
             f"distractor false-positive rate {_fmt(metrics.get('distractor_fpr'))} over "
             f"{metrics.get('distractor_frames', 0)} distractor-only frames, miss rate {_fmt(metrics.get('miss_rate'))}."]
    text = build_report(episodes=episodes, rounds=rounds, curves=curves, sources=sources,
                        figures={name: ctx.output(name).name for name in FIGURES}, best_policy=best, notes=notes,
                        protocols=judged)
    text += _limits_section(ctx)
    flights = episode_table.drop_columns(["traj_pos_m", *TRACE_LISTS]).to_pylist()
    if any(f["policy"] == "dagger@verify" for f in flights):
        search = sample_episodes(episode_table, policy="dagger@verify", regime="search")
        text += _verification_section(ctx, flights, search, occ, extent, targets, sources)
    else:
        plot_placeholder(ctx.output("search_tracks"), "search tracks: dagger@verify was left out of this run")
    ctx.output("report").write_text(text)
    ctx.summary.update(best_policy=best, episodes=len(episodes))


def _limits_section(ctx) -> str:
    """What one run of this profile cannot answer, and the study that does."""
    n = int(ctx.cfg.expert.nbranches)
    full, head = int(ctx.cfg.iql.steps_full), int(ctx.cfg.iql.steps_head)
    return ("\n## What this run cannot show\n\n"
            f"- **Claims across seeds.** This is one seed ({ctx.seed}); a paired test here holds within it. "
            "`make study` (`singer study`) flies seeds 0, 1 and 2 and writes \"X beats Y\" only where an exact McNemar "
            "test on the paired starts gives p < 0.05 and the direction holds in a majority of seeds.\n"
            f"- **Whether BC's failure is a data problem.** BC here trains on {n} RRT* branches per target; the "
            "paper trains on 110. `singer study scale` trains bc@plain, bc@centroid and dagger@centroid at 12, 36 "
            "and 110 branches over three seeds and flies them on the same seen starts.\n"
            f"- **IQL at the paper's budget.** IQL here trains {full:,} (full actor) / {head:,} (output layer) steps; "
            "the paper 100,000 / 10,000. `singer study iql_budget` trains both budgets on the same offline data and "
            "flies them on the same held-out hard starts.\n")


def _verification_section(ctx, flights, search, occ, extent, targets, sources) -> str:
    from singer.report.abstention import abstention_markdown
    from singer.report.figures import plot_search_phases
    from singer.report.verification import verification_markdown
    from singer.sim.frames import CONTROL_HZ

    plot_search_phases(ctx.output("search_tracks"), occupancy=occ, extent=extent, targets=targets, episodes=search,
                       title="dagger@verify from search starts (target out of view)")
    return ("\n## Beyond the paper: search and declared arrival\n\n"
             "`dagger@verify` (centroid + an arrival output + search demonstrations) declares its own arrival; "
             "`dagger@centroid` flies the same starts and is judged from outside. Declared success: declared inside "
             "the success distance with the target in view; false arrival: declared anywhere else; missed arrival: "
             "was there, never declared; SPL with the expert's RRT* path from the start as the shortest path, counting "
             "declared successes (SPL) or successes judged from outside (SPL (outside), the one both policies have). "
             "Rates with Wilson 95 % intervals, means with normal 95 % intervals.\n\n"
             + verification_markdown(flights,
                                     perception=str(ctx.cfg.perception.eval_backend)) + f"\n\n![search tracks]({ctx.output('search_tracks').name})\n\n"
             + "### Saying \"not found\" on absent queries\n\n"
             + abstention_markdown(flights, yaw_rate_rps=float(ctx.cfg.verify.search.yaw_rate_rps),
                                   control_hz=float(CONTROL_HZ), perception=str(ctx.cfg.perception.eval_backend))
             + "\n\n"
             + "Sources: episodes " + sources["evaluate.episodes"][:12] + "\n")


def _concat(tables):
    import pyarrow as pa

    return pa.concat_tables(tables) if tables else None


def _fmt(value) -> str:
    return "n/a" if value is None else f"{float(value):.3f}"


def _hash_of(ctx, name: str) -> str:
    import hashlib

    digest = hashlib.sha256()
    with open(ctx.input(name), "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()
