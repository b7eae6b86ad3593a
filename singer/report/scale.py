"""The data-scale aggregate: success and collision against one numeric setting (by default the
number of training branches per target), pooled over seeds, with paired tests at every point.

Called by `singer study` as `aggregate(ctx)`. Each member is one (point, stratum) pair: the
point is the value of `params.x` in the member's overrides (e.g. `expert.nbranches=36`), the
stratum the value of `params.stratum` (e.g. `seed=1`). Within a point, the members are the
seeds of a study (`singer.report.study`): per-seed counts, a pooled Wilson interval, a
seed-stratified bootstrap mean, and exact McNemar tests for `params.comparisons`
([A, B, regime]) on the starts both flew.

When every point flies the same starts (`evaluate.seen_branches` with nested branch sets),
one policy at two points is a paired comparison too: `params.trend` ([policy, regime]) tests
each point against the smallest, pairing flights within a stratum by start identity.

Outputs: report.md, curve.json, comparisons.json, scale_curve.png.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np

from singer.report.stats import compare, format_p, summarize_seeds
from singer.report.study import load_outcomes, verdict_line
from singer.report.tables import wilson_interval


def override_value(overrides: list[str], key: str) -> str | None:
    """The value the last override of `key` sets (`key=v`, `+key=v` or `++key=v`), or None."""
    value = None
    for item in overrides:
        name, _, text = item.partition("=")
        if name.lstrip("+") == key:
            value = text
    return value


def member_points(overrides: dict[str, list[str]], x_key: str, stratum_key: str) -> dict[str, tuple[float, str]]:
    """member -> (x, stratum); a member that does not set `x_key` is bad input."""
    out = {}
    for member, items in overrides.items():
        x = override_value(items, x_key)
        if x is None:
            raise ValueError(f"scale study: member '{member}' does not set {x_key} (its overrides: {items})")
        try:
            x_value = float(x)
        except ValueError:
            raise ValueError(f"scale study: member '{member}' sets {x_key}={x}, which is not a number") from None
        out[member] = (x_value, override_value(items, stratum_key) or "default")
    return out


def member_arms(overrides: dict[str, list[str]], arms: dict, stratum_key: str) -> dict[str, tuple[float, str]]:
    """member -> (arm index, stratum) for a study of switches (`params.arms`: name -> the
    overrides that make that arm; the first arm is the baseline every other is tested against).
    A member belongs to the arm whose overrides are its own less the stratum's; a member that
    matches none, or more than one, is bad input."""
    names = list(arms)
    wanted = {name: sorted(str(o) for o in arms[name] or []) for name in names}
    out = {}
    for member, items in overrides.items():
        own = sorted(str(o) for o in items if o.partition("=")[0].lstrip("+") != stratum_key)
        hits = [i for i, name in enumerate(names) if wanted[name] == own]
        if len(hits) != 1:
            raise ValueError(f"study params.arms: member '{member}' (overrides {items}, less {stratum_key}) "
                             + ("matches no arm" if not hits else f"matches arms {[names[i] for i in hits]}")
                             + f"; arms: {wanted}")
        out[member] = (float(hits[0]), override_value(items, stratum_key) or "default")
    return out


def _pct(x: float) -> str:
    return f"{100.0 * x:.1f}"


@dataclass(frozen=True)
class PointNames:
    """How a point is named: a switches study (`params.arms`) names its points by arm, a scale
    study by the value of `params.x`."""

    arms: tuple[str, ...] = ()

    def __call__(self, x: float) -> str:
        if self.arms:
            return self.arms[int(x)]
        return str(int(x)) if float(x).is_integer() else f"{x:g}"


def curve_rows(success: dict, collision: dict, points: dict, *, resamples: int, seed: int) -> list[dict]:
    """One row per (policy, regime, x): per-stratum counts, pooled and mean success, pooled collision."""
    keys = sorted({k for outcomes in success.values() for k in outcomes})
    xs = sorted({x for x, _ in points.values()})
    rows = []
    for policy, regime in keys:
        for x in xs:
            members = [m for m, (mx, _) in points.items() if mx == x and success[m].get((policy, regime))]
            if not members:
                continue
            by_stratum = {points[m][1]: list(success[m][(policy, regime)].values()) for m in members}
            s = summarize_seeds(by_stratum, seed=seed, resamples=resamples)
            hits = sum(sum(collision[m].get((policy, regime), {}).values()) for m in members)
            runs = sum(len(collision[m].get((policy, regime), {})) for m in members)
            c_low, c_high = wilson_interval(hits, runs)
            rows.append({"policy": policy, "regime": regime, "x": x, "per_stratum": {k: list(v) for k, v in s.per_seed.items()},
                         "success": s.pooled, "success_ci": [s.pooled_low, s.pooled_high], "mean": s.mean,
                         "mean_ci": [s.mean_low, s.mean_high], "collision": hits / runs if runs else float("nan"),
                         "collision_ci": [c_low, c_high], "flights": runs})
    return rows


def _verdict_row(verdict, names: PointNames, **fields) -> dict:
    t = verdict.test
    if names.arms:  # a switches study: name the points by arm (verdict_line reads these)
        fields["x_text"] = names(fields["x"])
        if "x_base" in fields:
            fields["x_base_text"] = names(fields["x_base"])
    return {**fields, "pairs": t.pairs, "a_only": t.a_only, "b_only": t.b_only, "p_value": t.p_value,
            "difference": t.difference, "seeds_ahead": verdict.seeds_ahead, "seeds_behind": verdict.seeds_behind,
            "seeds": verdict.seeds, "significant": verdict.significant, "sentence": verdict.sentence()}


def point_comparisons(success: dict, points: dict, comparisons, names: PointNames = PointNames()) -> list[dict]:
    """[A, B, regime] at every point: exact McNemar over that point's strata."""
    out = []
    for a, b, regime in comparisons:
        for x in sorted({x for x, _ in points.values()}):
            members = [m for m, (mx, _) in points.items() if mx == x]
            oa = {points[m][1]: success[m].get((a, regime), {}) for m in members}
            ob = {points[m][1]: success[m].get((b, regime), {}) for m in members}
            oa, ob = {k: v for k, v in oa.items() if v}, {k: v for k, v in ob.items() if v}
            if not oa or not ob:
                continue
            out.append(_verdict_row(compare(a, b, oa, ob), names, a=a, b=b, regime=regime, x=x, kind="variants"))
    return out


def trend_comparisons(success: dict, points: dict, trends, names: PointNames = PointNames()) -> list[dict]:
    """[policy, regime]: each point against the smallest, paired by start within a stratum."""
    xs = sorted({x for x, _ in points.values()})
    out = []
    for policy, regime in trends:
        base = {points[m][1]: success[m].get((policy, regime), {}) for m in points if points[m][0] == xs[0]}
        for x in xs[1:]:
            here = {points[m][1]: success[m].get((policy, regime), {}) for m in points if points[m][0] == x}
            common = {k for k in set(base) & set(here) if base[k] and here[k]}
            if not common:
                continue
            verdict = compare(f"{policy} at {names(x)}", f"{policy} at {names(xs[0])}",
                              {k: here[k] for k in common}, {k: base[k] for k in common})
            out.append(_verdict_row(verdict, names, a=policy, b=policy, regime=regime, x=x, x_base=xs[0], kind="trend"))
    return out


def smallest_significant(rows: list[dict], a: str, b: str, regime: str) -> float | None:
    """The smallest point where "A beats B" may be said (p < 0.05, A ahead in most seeds)."""
    wins = [r["x"] for r in rows if r["kind"] == "variants" and (r["a"], r["b"], r["regime"]) == (a, b, regime)
            and r["significant"] and r["a_only"] > r["b_only"]]
    return min(wins) if wins else None


def aggregate(ctx) -> None:
    """The curve and tests for the study's points: the values of `params.x` (a scale), or, with
    `params.arms`, the arms of a study of switches (each tested against the first). With
    `params.protocols`, everything once per protocol (the episodes' `success@P` columns)."""
    params = ctx.params
    perception = str(params.get("perception", "learned"))
    stratum_key = str(params.get("stratum", "seed"))
    overrides = {m: ctx.overrides[m] for m in ctx.members}
    arms = params.get("arms")
    names = PointNames(tuple(arms) if arms else ())
    if arms:
        x_key = "arm"
        points = member_arms(overrides, dict(arms), stratum_key)
    else:
        x_key = str(params.get("x", "expert.nbranches"))
        points = member_points(overrides, x_key, stratum_key)
    protocols = [str(p) for p in params.get("protocols") or []] or [None]
    judged = []
    for protocol in protocols:
        suffix = "" if protocol is None else f"@{protocol}"
        success = {m: _outcomes(ctx, m, perception, "success" + suffix) for m in ctx.members}
        collision = {m: _outcomes(ctx, m, perception, "collision" + suffix) for m in ctx.members}
        tag = {} if protocol is None else {"protocol": protocol}
        rows = [{**r, **tag} for r in curve_rows(success, collision, points,
                                                  resamples=int(params.get("bootstrap_resamples", 2000)),
                                                  seed=int(params.get("bootstrap_seed", 0)))]
        tests = point_comparisons(success, points, params.get("comparisons", []), names)
        tests += trend_comparisons(success, points, params.get("trend", []), names)
        judged.append({"protocol": protocol, "rows": rows, "tests": [{**t, **tag} for t in tests],
                       "figure": "scale_curve.png" if not judged else f"scale_curve_{protocol}.png"})
    rows = [r for j in judged for r in j["rows"]]
    tests = [t for j in judged for t in j["tests"]]
    ctx.output("curve.json").write_text(json.dumps(rows, indent=1, sort_keys=True))
    ctx.output("comparisons.json").write_text(json.dumps(tests, indent=1, sort_keys=True))
    for j in judged:
        _figure(ctx.output(j["figure"]), j["rows"], str(params.get("x_label", x_key)),
                regime=str(params.get("regime", "seen")), names=names)
    ctx.output("report.md").write_text(_markdown(ctx, judged, points, x_key, perception, names, stratum_key))
    multiple = len(judged) > 1
    ctx.summary.update(members=len(ctx.members), points=[names(x) if arms else x for x in sorted({x for x, _ in points.values()})],
                       rows=len(rows), significant=sum(t["significant"] for t in tests),
                       verdicts=[(f"[{t['protocol']}] " if multiple else "") + verdict_line(t) for t in tests])
    if protocols != [None]:
        ctx.summary["protocols"] = protocols


def _outcomes(ctx, member: str, perception: str, column: str) -> dict:
    import pyarrow.parquet as pq

    path = ctx.input(member, "evaluate.episodes")
    if column not in pq.read_schema(str(path)).names:
        raise ValueError(f"study: member '{member}''s episodes have no column {column}; add its protocol to "
                         "evaluate.protocol (or drop it from the study's params.protocols)")
    return load_outcomes(path, perception, column)


def _markdown(ctx, judged, points, x_key: str, perception: str, names: PointNames, stratum_key: str = "seed") -> str:
    xs = sorted({x for x, _ in points.values()})
    kind = "Study of switches" if names.arms else "Scale study"
    what = f"{len(xs)} arms ({', '.join(names(x) for x in xs)}; each tested against `{names(xs[0])}`)" \
        if names.arms else f"{len(xs)} values of `{x_key}` ({', '.join(names(x) for x in xs)})"
    lines = [f"# {kind} `{ctx.name}`", "", f"{len(ctx.members)} members at {what}; heatmaps: {perception}. Members:", ""]
    for m in ctx.members:
        lines.append(f"- `{m}` ({x_key} = {names(points[m][0])}, {stratum_key} {points[m][1]}): "
                     f"`{' '.join(ctx.overrides[m])}`")
    for j in judged:
        if j["protocol"] is not None:
            lines += ["", f"## Judged under `{j['protocol']}`"]
        lines += _section(ctx, j["rows"], j["tests"], x_key, stratum_key, j["figure"],
                          "###" if j["protocol"] is not None else "##", names)
    return "\n".join(lines)


def _section(ctx, rows, tests, x_key: str, stratum_key: str, figure: str, level: str, names: PointNames) -> list[str]:
    lines = ["", f"{level} Success and collision at each point", "",
              "Pooled over the members at each point, with Wilson 95 % intervals; the mean over members has a bootstrap "
              "95 % interval that resamples flights within each member.", "",
              f"| policy | regime | {x_key} | per member (successes/flights) | success % [95 % CI] | "
              "mean over members % [95 % CI] | collision % [95 % CI] |",
              "|---|---|---|---|---|---|---|"]
    for r in rows:
        per = ", ".join(f"{stratum_key} {k}: {v[0]}/{v[1]}" for k, v in sorted(r["per_stratum"].items()))
        lines.append(f"| {r['policy']} | {r['regime']} | {names(r['x'])} | {per} | {_pct(r['success'])} "
                     f"[{_pct(r['success_ci'][0])}, {_pct(r['success_ci'][1])}] | {_pct(r['mean'])} "
                     f"[{_pct(r['mean_ci'][0])}, {_pct(r['mean_ci'][1])}] | {_pct(r['collision'])} "
                     f"[{_pct(r['collision_ci'][0])}, {_pct(r['collision_ci'][1])}] |")
    lines += ["", f"{level} Paired tests", "",
              "Exact McNemar on the starts both sides flew, pairs within a member. A claim needs p < 0.05 and the same "
              "direction in a majority of members. Trend rows pair one policy's flights at two points on the same starts.",
              "", f"| A | B | regime | {x_key} | pairs | A-only | B-only | paired difference (pts) | p | members ahead / behind |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for t in tests:
        a = t["a"] if t["kind"] == "variants" else f"{t['a']} at {names(t['x'])}"
        b = t["b"] if t["kind"] == "variants" else f"{t['b']} at {names(t['x_base'])}"
        lines.append(f"| {a} | {b} | {t['regime']} | {names(t['x'])} | {t['pairs']} | {t['a_only']} | {t['b_only']} | "
                     f"{100 * t['difference']:+.1f} | {format_p(t['p_value'])} | "
                     f"{t['seeds_ahead']} / {t['seeds_behind']} of {t['seeds']} |")
    lines += ["", f"{level} What the tests allow us to say", ""]
    for a, b, regime in ctx.params.get("comparisons", []):
        first = smallest_significant(tests, a, b, regime)
        where = (f"from {x_key} = {names(first)} on (the smallest point where it is significant)" if first is not None
                 else "at none of the points measured")
        lines.append(f"- {a} beats {b} on {regime} {where}.")
    lines += [f"- {x_key} = {names(t['x'])}: {t['sentence']}" for t in tests]
    lines += ["", f"![success and collision at each point]({figure})", ""]
    return lines


def _figure(path, rows, x_label: str, regime: str, names: PointNames = PointNames()) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shown = [r for r in rows if r["regime"] == regime]
    policies = sorted({r["policy"] for r in shown})
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.6), dpi=110)
    xs = sorted({r["x"] for r in shown})
    for i, policy in enumerate(policies):
        mine = sorted((r for r in shown if r["policy"] == policy), key=lambda r: r["x"])
        color = plt.cm.tab10(i % 10)
        for ax, what in zip(axes, ("success", "collision")):
            x = np.array([r["x"] for r in mine])
            y = np.array([100 * r[what] for r in mine])
            low = np.array([100 * r[f"{what}_ci"][0] for r in mine])
            high = np.array([100 * r[f"{what}_ci"][1] for r in mine])
            ax.errorbar(x, y, yerr=[y - low, high - y], color=color, marker="o", ms=4, capsize=3, lw=1.2, label=policy)
            if what == "success":
                for r in mine:
                    for k, (wins, n) in sorted(r["per_stratum"].items()):
                        if n:
                            ax.plot(r["x"], 100 * wins / n, ".", color=color, alpha=0.45, ms=5)
    for ax, what in zip(axes, ("success", "collision")):
        if xs and min(xs) > 0 and not names.arms:
            ax.set_xscale("log")
        ax.set_xticks(xs, [names(x) for x in xs])
        ax.minorticks_off()
        ax.set_xlabel(x_label)
        ax.set_ylabel(f"{what} % ({regime})")
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="upper left")
    axes[0].set_title("success: pooled (Wilson 95 %), dots per seed", fontsize=9)
    axes[1].set_title("collision: pooled (Wilson 95 %)", fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
