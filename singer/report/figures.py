"""The report's figures as PNG files, byte-identical for identical inputs.

Figures are drawn on `matplotlib.figure.Figure` with the Agg canvas (no pyplot, so no global
state and no display backend), under matplotlib's default style so a user's matplotlibrc
cannot change the bytes, at a fixed dpi, and saved without the "Software" PNG text chunk
(the only metadata matplotlib writes that could differ between installations).

Geometry conventions for the top-down views: `occupancy` is an (H, W) bool grid of the
scene's obstacles in the horizontal plane, row i covering y from `ymin + i * dy` (row 0 at
the bottom, i.e. `origin="lower"`), column j covering x from `xmin + j * dx`, with
`extent = (xmin, xmax, ymin, ymax)` in metres, world frame. Trajectories are the episodes'
`traj_pos_m` (flattened (T, 3) or (T, 3)); targets map a query to its world (x, y[, z]).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import textwrap

import matplotlib
import matplotlib.style
import numpy as np
import pyarrow as pa
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.patches import Circle, Patch

from singer.report.tables import OUTCOMES, TableRow, load_curves, load_rounds, policy_label

DPI = 110
OUTCOME_COLORS = {
    "success": "#2e7d32",
    "collision": "#c62828",
    "out_of_sight": "#ef6c00",
    "timeout": "#6a1b9a",
}
OUTCOME_HATCHES = {"collision": "//", "out_of_sight": "xx", "timeout": ".."}
OUTCOME_LABELS = {"success": "success", "collision": "collision",
                  "out_of_sight": "target out of sight", "timeout": "timeout"}
# Distinct colours per series, assigned by sorted name so they do not depend on input order.
SERIES_COLORS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf")


def _new_figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig: Figure, path) -> Path:
    """Write a figure as PNG at the fixed dpi without build metadata; returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png", dpi=DPI, metadata={"Software": None})
    return path


def _default_style():
    return matplotlib.style.context("default")


def _series_color(names: Sequence[str], name: str) -> str:
    return SERIES_COLORS[sorted(set(names)).index(name) % len(SERIES_COLORS)]


# ---------------------------------------------------------------------------------------
# Outcome breakdown (paper Fig. 4)
# ---------------------------------------------------------------------------------------

def plot_outcome_breakdown(path, breakdown: Sequence[TableRow], *, title: str | None = None) -> Path:
    """Per variant: success share above the axis; collision, out-of-sight and timeout
    shares stacked below it, hatched. `breakdown` is `tables.outcome_breakdown(...)`.
    Variants without episodes keep their slot, labelled n/a."""
    if not breakdown:
        raise ValueError("plot_outcome_breakdown needs at least one variant row")
    with _default_style():
        fig = _new_figure(max(6.0, 1.2 * len(breakdown) + 2.0), 4.2)
        ax = fig.add_subplot(1, 1, 1)
        x = np.arange(len(breakdown))
        labels = []
        for i, row in enumerate(breakdown):
            s = row.summary
            name = policy_label(row.keys["policy"])
            labels.append(textwrap.fill(name, 13) + ("" if s.runs else "\n(n/a)"))
            if not s.runs:
                continue
            succ = s.outcomes["success"] / s.runs
            ax.bar(x[i], 100 * succ, width=0.6, color=OUTCOME_COLORS["success"], edgecolor="black",
                   linewidth=0.6)
            ax.text(x[i], 100 * succ + 2, f"{100 * succ:.0f}%", ha="center", va="bottom", fontsize=8)
            bottom = 0.0
            for outcome in ("collision", "out_of_sight", "timeout"):
                share = 100 * s.outcomes[outcome] / s.runs
                if share <= 0:
                    continue
                ax.bar(x[i], -share, width=0.6, bottom=-bottom, color=OUTCOME_COLORS[outcome],
                       alpha=0.55, hatch=OUTCOME_HATCHES[outcome], edgecolor="black", linewidth=0.6)
                bottom += share
            ax.text(x[i], -bottom - 2, f"n={s.runs}", ha="center", va="top", fontsize=7)
        ax.axhline(0, color="black", linewidth=1.0)
        ax.set_xticks(x)
        ax.set_xticklabels(labels, fontsize=8)
        ax.set_ylim(-115, 115)
        ax.set_yticks([-100, -50, 0, 50, 100])
        ax.set_yticklabels(["100%", "50%", "0", "50%", "100%"])
        ax.set_ylabel("share of episodes (failures below the axis)")
        handles = [Patch(facecolor=OUTCOME_COLORS["success"], edgecolor="black", label="success")]
        handles += [Patch(facecolor=OUTCOME_COLORS[o], alpha=0.55, hatch=OUTCOME_HATCHES[o],
                          edgecolor="black", label=OUTCOME_LABELS[o])
                    for o in ("collision", "out_of_sight", "timeout")]
        ax.legend(handles=handles, fontsize=7, loc="upper right", ncol=2)
        ax.set_title(title or "Outcome breakdown per variant", fontsize=10)
        fig.tight_layout()
        return save_figure(fig, path)


# ---------------------------------------------------------------------------------------
# DAgger curve (paper Fig. 5) and BC losses
# ---------------------------------------------------------------------------------------

def plot_dagger_curve(path, rounds, *, baselines: Mapping[str, float] | None = None) -> Path:
    """Validation success (solid) and collision (dotted) per DAgger round for each variant,
    the chosen (rolled-back-to) round starred. `baselines` optionally draws a horizontal
    line per variant name (e.g. the BC policy's validation success)."""
    rows = load_rounds(rounds)
    if not rows:
        raise ValueError("plot_dagger_curve needs at least one round")
    variants = sorted({str(r["variant"]) for r in rows})
    with _default_style():
        fig = _new_figure(6.4, 4.0)
        ax = fig.add_subplot(1, 1, 1)
        for variant in variants:
            sel = [r for r in rows if r["variant"] == variant]
            color = _series_color(variants, variant)
            rnd = np.array([int(r["round"]) for r in sel])
            succ = 100 * np.array([float(r["val_success"]) for r in sel])
            coll = 100 * np.array([float(r["val_collision"]) for r in sel])
            ax.plot(rnd, succ, "-o", color=color, markersize=4, label=f"{variant}: success")
            ax.plot(rnd, coll, ":", color=color, linewidth=1.2, label=f"{variant}: collision")
            for r, s in zip(sel, succ):
                if bool(r["chosen"]):
                    ax.plot([int(r["round"])], [s], marker="*", markersize=16, color=color,
                            markeredgecolor="black", linestyle="none")
                    ax.annotate(f"chosen: round {int(r['round'])}, {s:.0f}%",
                                (int(r["round"]), s), textcoords="offset points", xytext=(6, 8),
                                fontsize=7, color=color)
            if baselines and variant in baselines:
                ax.axhline(100 * float(baselines[variant]), color=color, linestyle="--",
                           linewidth=0.8, label=f"{variant}: baseline")
        ax.set_xlabel("DAgger round")
        ax.set_ylabel("validation rate (%)")
        ax.set_ylim(-3, 105)
        ax.xaxis.get_major_locator().set_params(integer=True)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="best")
        ax.set_title("DAgger: validation success per round (star: chosen round)", fontsize=10)
        fig.tight_layout()
        return save_figure(fig, path)


def plot_bc_losses(path, curves) -> Path:
    """BC train (solid) and validation (dashed) loss per epoch, one panel per phase."""
    rows = load_curves(curves)
    if not rows:
        raise ValueError("plot_bc_losses needs at least one curve row")
    phases = sorted({str(r["phase"]) for r in rows}, key=lambda p: (p != "history", p))
    variants = sorted({str(r["variant"]) for r in rows})
    with _default_style():
        fig = _new_figure(4.2 * len(phases) + 0.6, 3.6)
        for k, phase in enumerate(phases):
            ax = fig.add_subplot(1, len(phases), k + 1)
            positive = True
            for variant in variants:
                sel = [r for r in rows if r["variant"] == variant and r["phase"] == phase]
                if not sel:
                    continue
                color = _series_color(variants, variant)
                ep = [int(r["epoch"]) for r in sel]
                tr = [float(r["train_loss"]) for r in sel]
                va = [float(r["val_loss"]) for r in sel]
                positive &= min(tr + va) > 0
                ax.plot(ep, tr, "-", color=color, label=f"{variant} train")
                ax.plot(ep, va, "--", color=color, label=f"{variant} val")
            if positive:
                ax.set_yscale("log")
            ax.set_xlabel("epoch")
            ax.set_ylabel("MSE loss")
            ax.set_title(f"BC {phase} phase", fontsize=10)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7)
        fig.tight_layout()
        return save_figure(fig, path)


# ---------------------------------------------------------------------------------------
# Top-down views
# ---------------------------------------------------------------------------------------

def _check_occupancy(occupancy, extent) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    occ = np.asarray(occupancy)
    if occ.ndim != 2:
        raise ValueError(f"occupancy must be an (H, W) grid, got shape {occ.shape}")
    ext = tuple(float(v) for v in extent)
    if len(ext) != 4 or not (ext[0] < ext[1] and ext[2] < ext[3]):
        raise ValueError(f"extent must be (xmin, xmax, ymin, ymax) with min < max, got {extent}")
    return occ.astype(bool), ext


def trajectory_xyz(episode: Mapping) -> np.ndarray:
    """An episode's path as (T, 3) metres, from its flattened `traj_pos_m`."""
    traj = np.asarray(episode["traj_pos_m"], dtype=np.float64)
    if traj.ndim == 1:
        if traj.size % 3:
            raise ValueError(f"traj_pos_m has {traj.size} values, not a multiple of 3")
        traj = traj.reshape(-1, 3)
    if traj.ndim != 2 or traj.shape[1] != 3:
        raise ValueError(f"traj_pos_m must be (T, 3) or flattened, got shape {traj.shape}")
    return traj


VIEW_MARGIN_M = 0.25


def view_limits(ext, targets: Mapping[str, Sequence[float]] | None = None, paths: Sequence[np.ndarray] = ()
                ) -> tuple[float, float, float, float]:
    """(xmin, xmax, ymin, ymax) that hold the occupancy extent, every target and every path
    point, with a margin: a target on a wall just outside the flyable bounds (the green clock
    at y = 5.96 m) and a track that ends there stay in the frame."""
    xs = [ext[0], ext[1]] + [float(t[0]) for t in (targets or {}).values()]
    ys = [ext[2], ext[3]] + [float(t[1]) for t in (targets or {}).values()]
    for p in paths:
        p = np.asarray(p, dtype=np.float64).reshape(-1, 2) if len(p) else np.zeros((0, 2))
        finite = p[np.all(np.isfinite(p), axis=1)]
        if len(finite):
            xs += [float(finite[:, 0].min()), float(finite[:, 0].max())]
            ys += [float(finite[:, 1].min()), float(finite[:, 1].max())]
    lo_x, hi_x, lo_y, hi_y = min(xs), max(xs), min(ys), max(ys)
    pad = lambda lo, hi, a, b: (lo - VIEW_MARGIN_M if lo < a else lo, hi + VIEW_MARGIN_M if hi > b else hi)  # noqa: E731
    x0, x1 = pad(lo_x, hi_x, ext[0], ext[1])
    y0, y1 = pad(lo_y, hi_y, ext[2], ext[3])
    return x0, x1, y0, y1


def _draw_scene(ax, occ, ext, targets: Mapping[str, Sequence[float]] | None, *,
                label_targets: bool = True, paths: Sequence[np.ndarray] = ()):
    ax.imshow(occ, origin="lower", extent=ext, cmap="Greys", vmin=0, vmax=1.6,
              interpolation="nearest")
    for query in sorted(targets or {}):
        x, y = float(targets[query][0]), float(targets[query][1])
        ax.plot([x], [y], marker="*", markersize=13, color="gold", markeredgecolor="black",
                linestyle="none")
        if label_targets:
            ax.annotate(query, (x, y), textcoords="offset points", xytext=(5, 5), fontsize=7)
    view = view_limits(ext, targets, paths)
    ax.set_xlim(view[0], view[1])
    ax.set_ylim(view[2], view[3])
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _topdown_axes(occupancy, extent, targets, tracks):
    """A figure sized to the view of `tracks` and `targets`, the scene drawn on its one axes."""
    occ, ext = _check_occupancy(occupancy, extent)
    view = view_limits(ext, targets, tracks)
    fig = _new_figure(6.4, 6.4 * (view[3] - view[2]) / (view[1] - view[0]) * 0.9 + 0.8)
    ax = fig.add_subplot(1, 1, 1)
    _draw_scene(ax, occ, ext, targets, paths=tracks)
    return fig, ax


def plot_topdown_trajectories(path, *, occupancy, extent, episodes: Sequence[Mapping],
                              targets: Mapping[str, Sequence[float]] | None = None,
                              title: str | None = None) -> Path:
    """Episodes' paths over the scene's occupancy, coloured by outcome; starts as circles,
    targets as stars. `episodes` are rows with `traj_pos_m` and `outcome`."""
    tracks = [trajectory_xyz(e)[:, :2] for e in episodes]
    with _default_style():
        fig, ax = _topdown_axes(occupancy, extent, targets, tracks)
        counts = {o: 0 for o in OUTCOMES}
        for outcome in OUTCOMES:
            paths = [trajectory_xyz(e)[:, :2] for e in episodes if e["outcome"] == outcome]
            paths = [p for p in paths if len(p)]
            counts[outcome] = len(paths)
            if not paths:
                continue
            ax.add_collection(LineCollection(paths, colors=OUTCOME_COLORS[outcome],
                                             linewidths=1.0, alpha=0.8))
            starts = np.array([p[0] for p in paths])
            ends = np.array([p[-1] for p in paths])
            ax.plot(starts[:, 0], starts[:, 1], "o", markersize=3, color=OUTCOME_COLORS[outcome])
            if outcome == "collision":
                ax.plot(ends[:, 0], ends[:, 1], "x", markersize=5, color=OUTCOME_COLORS[outcome])
        for e in episodes:
            if e["outcome"] not in OUTCOMES:
                raise ValueError(f"unknown outcome {e['outcome']!r} in a trajectory")
        handles = [Patch(color=OUTCOME_COLORS[o], label=f"{OUTCOME_LABELS[o]} ({counts[o]})")
                   for o in OUTCOMES if counts[o]]
        if handles:
            ax.legend(handles=handles, fontsize=7, loc="upper right")
        ax.set_title(title or "Top-down trajectories by outcome", fontsize=10)
        fig.tight_layout()
        return save_figure(fig, path)


def sample_episodes(episodes, *, policy: str | None = None, regime: str | None = None,
                    perception: str | None = None, outcomes: Sequence[str] | None = None,
                    per_outcome: int | None = None) -> list[dict]:
    """Episode rows (with their trajectories) to draw, deterministically: filtered, ordered
    by (query, branch_id, episode), and at most `per_outcome` of each outcome."""
    small = ("policy", "regime", "perception", "query", "episode", "branch_id", "outcome")
    if isinstance(episodes, pa.Table):
        missing = [c for c in small + ("traj_pos_m",) if c not in episodes.column_names]
        if missing:
            raise ValueError(f"episodes is missing column(s) {missing}")
        keys = episodes.select(list(small)).to_pylist()
    else:
        episodes = list(episodes)
        keys = episodes
    conditions = {"policy": policy, "regime": regime, "perception": perception}
    picked = [i for i, r in enumerate(keys)
              if all(v is None or r[k] == v for k, v in conditions.items())
              and (outcomes is None or r["outcome"] in outcomes)]
    picked.sort(key=lambda i: (str(keys[i]["query"]), int(keys[i]["branch_id"]),
                               int(keys[i]["episode"]), i))
    if per_outcome is not None:
        seen: dict[str, int] = {}
        kept = []
        for i in picked:
            o = keys[i]["outcome"]
            if seen.get(o, 0) < per_outcome:
                seen[o] = seen.get(o, 0) + 1
                kept.append(i)
        picked = kept
    if isinstance(episodes, pa.Table):
        return episodes.take(pa.array(picked, type=pa.int64())).to_pylist() if picked else []
    return [dict(episodes[i]) for i in picked]


def plot_failure_examples(path, *, occupancy, extent, episodes: Sequence[Mapping],
                          targets: Mapping[str, Sequence[float]] | None = None,
                          final_frames: Sequence[np.ndarray | None] | None = None) -> Path:
    """One column per failed episode: its top-down path (and the target it was sent to);
    below it the episode's final camera frame when `final_frames` gives one."""
    if not episodes:
        raise ValueError("plot_failure_examples needs at least one episode")
    if final_frames is not None and len(final_frames) != len(episodes):
        raise ValueError(f"final_frames has {len(final_frames)} entries for {len(episodes)} episodes")
    occ, ext = _check_occupancy(occupancy, extent)
    has_frames = final_frames is not None and any(f is not None for f in final_frames)
    n = len(episodes)
    with _default_style():
        fig = _new_figure(3.2 * n, 3.4 + (2.2 if has_frames else 0.0))
        for k, ep in enumerate(episodes):
            ax = fig.add_subplot(2 if has_frames else 1, n, k + 1)
            own = {ep["query"]: targets[ep["query"]]} if targets and ep.get("query") in targets else targets
            xy = trajectory_xyz(ep)[:, :2]
            _draw_scene(ax, occ, ext, own, label_targets=False, paths=[xy])
            color = OUTCOME_COLORS.get(ep["outcome"], "black")
            if len(xy):
                ax.plot(xy[:, 0], xy[:, 1], "-", color=color, linewidth=1.4)
                ax.plot([xy[0, 0]], [xy[0, 1]], "o", color=color, markersize=4)
                ax.plot([xy[-1, 0]], [xy[-1, 1]], "x", color=color, markersize=7)
            ax.set_title(f"{ep.get('query', '')}\n{OUTCOME_LABELS.get(ep['outcome'], ep['outcome'])}"
                         f", {float(ep.get('final_distance_m', float('nan'))):.2f} m", fontsize=8)
            ax.tick_params(labelsize=6)
            if has_frames:
                axf = fig.add_subplot(2, n, n + k + 1)
                frame = final_frames[k]
                if frame is not None:
                    axf.imshow(_as_rgb(frame))
                axf.set_axis_off()
                axf.set_title("final frame" if frame is not None else "no frame", fontsize=7)
        fig.tight_layout()
        return save_figure(fig, path)


# ---------------------------------------------------------------------------------------
# Heatmap and centroid examples (paper Fig. 3)
# ---------------------------------------------------------------------------------------

def _as_rgb(image) -> np.ndarray:
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"an RGB frame must be (H, W, 3), got shape {img.shape}")
    if img.dtype != np.uint8:
        img = np.clip(np.asarray(img, dtype=np.float64), 0.0, 1.0)
    return img


def centroid_pixel(features: Sequence[float], width: int, height: int) -> tuple[float, float, float]:
    """(x, y, radius) in imshow pixel coordinates for centroid features (b, e, s).

    Inverts the perception convention b = 2 cx / W - 1, e = 2 cy / H - 1 with (cx, cy) in
    continuous image coordinates (0 at the left/top edge), so pixel centre j is at j + 0.5;
    the radius is that of a disc covering the activated share s of the image.
    """
    b, e, s = (float(v) for v in features)
    cx = (b + 1.0) * width / 2.0
    cy = (e + 1.0) * height / 2.0
    radius = float(np.sqrt(max(s, 0.0) * width * height / np.pi))
    return cx - 0.5, cy - 0.5, radius


def plot_heatmap_examples(path, examples: Sequence[Mapping]) -> Path:
    """One row per example: RGB frame | turbo heatmap with its 75th-percentile contour and
    the centroid (cross, with a disc of the apparent size).

    Each example: `rgb` (H, W, 3), `heatmap` (H, W) raw map (uint8 0..255 or float), and
    `centroid` (b, e, s); optional `title`.
    """
    if not examples:
        raise ValueError("plot_heatmap_examples needs at least one example")
    n = len(examples)
    with _default_style():
        first = np.asarray(examples[0]["rgb"])
        aspect = first.shape[0] / max(first.shape[1], 1)
        fig = _new_figure(7.0, n * (3.3 * aspect + 0.6) + 0.2)
        for k, ex in enumerate(examples):
            rgb = _as_rgb(ex["rgb"])
            heat = np.asarray(ex["heatmap"])
            if heat.ndim != 2 or heat.shape != rgb.shape[:2]:
                raise ValueError(f"example {k}: heatmap shape {heat.shape} does not match the "
                                 f"frame's {rgb.shape[:2]}")
            heat = heat.astype(np.float64) / 255.0 if heat.dtype == np.uint8 else heat.astype(np.float64)
            h, w = heat.shape
            ax_rgb = fig.add_subplot(n, 2, 2 * k + 1)
            ax_rgb.imshow(rgb, interpolation="nearest")
            ax_rgb.set_axis_off()
            ax_rgb.set_title(str(ex.get("title", f"example {k + 1}")), fontsize=8)
            ax_h = fig.add_subplot(n, 2, 2 * k + 2)
            ax_h.imshow(heat, cmap="turbo", vmin=0.0, vmax=max(1.0, float(heat.max())),
                        interpolation="nearest")
            threshold = float(np.percentile(heat, 75))
            if heat.max() > threshold:
                ax_h.contour(heat, levels=[threshold], colors="white", linewidths=0.8)
            x, y, r = centroid_pixel(ex["centroid"], w, h)
            ax_h.add_patch(Circle((x, y), r, fill=False, edgecolor="white", linestyle="--",
                                  linewidth=1.0))
            ax_h.plot([x], [y], marker="+", markersize=14, markeredgewidth=2.0, color="white")
            ax_h.plot([(w - 1) / 2.0], [(h - 1) / 2.0], marker=".", color="black", markersize=4)
            b, e, s = (float(v) for v in ex["centroid"])
            ax_h.set_title(f"heatmap: b={b:+.2f} e={e:+.2f} s={s:.2f}", fontsize=8)
            ax_h.set_xlim(-0.5, w - 0.5)
            ax_h.set_ylim(h - 0.5, -0.5)
            ax_h.set_axis_off()
        fig.tight_layout()
        return save_figure(fig, path)


def plot_placeholder(path, message: str) -> Path:
    """A small figure that says why the real one is not drawn (e.g. its inputs were left out of
    the run), so every declared figure exists and says what happened."""
    with _default_style():
        fig = Figure(figsize=(4.0, 1.2))
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
        ax.set_axis_off()
        ax.text(0.5, 0.5, textwrap.fill(message, 48), ha="center", va="center", fontsize=8, transform=ax.transAxes)
        return save_figure(fig, path)


def standard_figures(out_dir, *, breakdown: Sequence[TableRow] | None = None, rounds=None,
                     curves=None, baselines: Mapping[str, float] | None = None) -> dict[str, str]:
    """Write the figures that need only the tables (outcomes, DAgger curve, BC losses) into
    `out_dir`; returns name -> file name (relative to out_dir) for those it could draw."""
    out_dir = Path(out_dir)
    written = {}
    if breakdown and any(r.summary.runs for r in breakdown):
        written["outcomes"] = plot_outcome_breakdown(out_dir / "outcomes.png", breakdown).name
    if rounds is not None and load_rounds(rounds):
        written["dagger_curve"] = plot_dagger_curve(out_dir / "dagger_curve.png", rounds,
                                                    baselines=baselines).name
    if curves is not None and load_curves(curves):
        written["bc_loss"] = plot_bc_losses(out_dir / "bc_loss.png", curves).name
    return written


__all__ = [
    "DPI", "centroid_pixel", "plot_bc_losses", "plot_dagger_curve",
    "plot_failure_examples", "plot_heatmap_examples", "plot_outcome_breakdown", "plot_placeholder",
    "plot_topdown_trajectories", "sample_episodes", "save_figure", "standard_figures",
    "trajectory_xyz",
]


PHASE_COLORS = {"searching": "#f9a825", "flying": "#1565c0", "declared": "#2e7d32", "false": "#c62828"}


def plot_search_phases(path, *, occupancy, extent, episodes: Sequence[Mapping],
                       targets: Mapping[str, Sequence[float]] | None = None, title: str | None = None,
                       control_hz: float = 20.0) -> Path:
    """Top-down tracks of the `search` regime coloured by phase: searching (before the
    target was first in view), flying (after), and where the policy declared arrival (a
    green dot at the target, a red cross elsewhere). Rows need traj_pos_m, first_in_view_s,
    declared and declared_at_target."""
    tracks = [trajectory_xyz(e)[:, :2] for e in episodes]
    with _default_style():
        fig, ax = _topdown_axes(occupancy, extent, targets, tracks)
        searching, flying = [], []
        declared = {"declared": [], "false": []}
        for e, track in zip(episodes, tracks):
            if len(track) == 0:
                continue
            first = e.get("first_in_view_s")
            split = len(track) if first is None or not np.isfinite(first) else min(len(track), int(round(first * control_hz)) + 1)
            if split > 1:
                searching.append(track[:split])
            if split < len(track):
                flying.append(track[max(split - 1, 0):])
            if e.get("declared"):
                declared["declared" if e.get("declared_at_target") else "false"].append(track[-1])
        for name, paths in (("searching", searching), ("flying", flying)):
            if paths:
                ax.add_collection(LineCollection(paths, colors=PHASE_COLORS[name], linewidths=1.0, alpha=0.85))
        starts = np.array([t[0] for t in tracks if len(t)])
        if len(starts):
            ax.plot(starts[:, 0], starts[:, 1], "o", markersize=3, color="#424242")
        for name, marker in (("declared", "o"), ("false", "x")):
            if declared[name]:
                pts = np.array(declared[name])
                ax.plot(pts[:, 0], pts[:, 1], marker, markersize=6, color=PHASE_COLORS[name])
        handles = [Patch(color=PHASE_COLORS["searching"], label=f"searching ({len(searching)})"),
                   Patch(color=PHASE_COLORS["flying"], label=f"flying after first sight ({len(flying)})"),
                   Patch(color=PHASE_COLORS["declared"], label=f"declared at the target ({len(declared['declared'])})"),
                   Patch(color=PHASE_COLORS["false"], label=f"declared elsewhere ({len(declared['false'])})")]
        ax.legend(handles=handles, fontsize=7, loc="upper right")
        ax.set_title(title or "Search starts: tracks by phase", fontsize=10)
        fig.tight_layout()
        return save_figure(fig, path)
