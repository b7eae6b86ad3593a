"""Evaluation protocols: how a flown evaluation episode is judged, as data.

A protocol names a horizon, a success rule, a collision rule, a field-of-view rule and a
success radius. `judge(trace, protocol)` is the one function that turns a flight's per-state
trace (the episodes table's `trace_*` columns, `singer.sim.episode.Episode.trace`) into an
`Outcome`; it runs after the flights (the `evaluate` stage), so adding or changing a protocol
recomputes tables, never a flight.

Two protocols ship (`BUILTIN`):

- `paper_text`, the rules of the text of "Enhancing SINGER" as singer's flights apply them:
  the flight's own step limit (1.5x the reference's length, at least +40 steps, at most
  `sim.max_time_s`); success when the final state is within the success distance (2 m) with the
  target in view; the window ends early once the drone has settled at the goal (the flight's
  own settle rule, recorded in the trace). Its judgement is the flight's `outcome` column.
- `reference`, the rules of the code that made the paper's numbers: the branch's own duration
  rounded to whole seconds (`reference_steps`); success at the first state within r1 + 0.3 m
  of the target's centroid (r1: the target's goal-circle radius) with no collision before it, a
  collision at the same state counting as a collision; the field of view is logged (the trace
  keeps the yaw error), not enforced; a collision after the goal does not count.

Both count a collision as the flight's own test: clearance below `sim.collision_radius_m`, or
out of the bounds. A collision ends a flight, so a protocol cannot ask for a smaller radius or
for leaving the bounds to be harmless: the states after it were never flown.

**Exactness.** A judgement is exact when the trace holds every state the protocol looks at:
its window (states 0 .. horizon) lies inside the trace, or the trace ended on a collision or a
declared arrival (what the policy flew, judged as flown), or the protocol decided before the
trace ended (a collision, a first entry under `before_success`, its own settle). Evaluation
flights fly on after their outcome is decided until the reference horizon
(`singer.learn.jobs.episode_for`), and the reference horizon never exceeds a flight's length,
so both built-in protocols are exact on every flight; `Outcome.exact` says so per flight, for
any protocol.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass

import numpy as np

HORIZONS = ("paper_text", "reference")             # trace's horizon_steps | reference_steps
SUCCESS_RULES = ("final_state", "first_entry")
COLLISION_RULES = ("any", "before_success")
FOV_RULES = ("in_view", "yaw", "none")             # singer's camera test | |yaw error| <= limit | not enforced
RADII = ("success_distance", "goal_radius")        # the flight's success distance | the target's r1
TRACE_ENDS = ("collision", "declared", "settled", "out_of_sight", "limit")
OUTCOMES = ("success", "collision", "timeout", "out_of_sight")
NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")

# The trace in the episodes table: per-state lists (entry k = the state after k control steps,
# the start included, to the flight's end) and the flight's own rules, one value per flight.
TRACE_LISTS = {"trace_distance_m": "float64", "trace_in_view": "bool", "trace_yaw_error_deg": "float32",
               "trace_clearance_m": "float32", "trace_collision": "bool", "trace_out_of_bounds": "bool",
               "trace_speed_mps": "float64"}
TRACE_SCALARS = {"trace_end": "string", "horizon_steps": "int64", "reference_steps": "int64",
                 "goal_radius_m": "float64", "success_distance_m": "float64", "settle_steps": "int64",
                 "settle_speed_mps": "float64"}
TRACE_COLUMNS = (*TRACE_LISTS, *TRACE_SCALARS)
# Per protocol, the judged columns of the evaluate stage's table, named `<column>@<protocol>`.
JUDGED_COLUMNS = {"outcome": "string", "success": "bool", "collision": "bool", "final_distance_m": "float32",
                  "judged_step": "int64", "exact": "bool"}
PROTOCOLS_KEY = b"singer.protocols"  # the judged table's schema metadata: the protocols' definitions (JSON)


@dataclass(frozen=True)
class Protocol:
    """How a flight is judged; see the module docstring for the rules' meaning.

    radius_plus_m is added to the radius (`reference`: 0.3 m, twice the collision radius);
    settle ends the window at the flight's own settle (the flight's settle rule, recorded in
    the trace); yaw_limit_deg is the half field of view of `fov: yaw` (42.5 deg: the 85 deg the
    reference code logs)."""

    name: str
    horizon: str
    success: str
    collision: str
    fov: str
    radius: str
    radius_plus_m: float = 0.0
    settle: bool = False
    yaw_limit_deg: float = 42.5
    desc: str = ""

    def __post_init__(self):
        problems = []
        if not (isinstance(self.name, str) and NAME.fullmatch(self.name)):
            problems.append(f"name {self.name!r}: expected a letter, then letters, digits or _ (it names columns)")
        for key, allowed in (("horizon", HORIZONS), ("success", SUCCESS_RULES), ("collision", COLLISION_RULES),
                             ("fov", FOV_RULES), ("radius", RADII)):
            if getattr(self, key) not in allowed:
                problems.append(f"{key} {getattr(self, key)!r}: expected one of {', '.join(allowed)}")
        if not (np.isfinite(self.radius_plus_m) and self.radius_plus_m >= 0):
            problems.append(f"radius_plus_m {self.radius_plus_m!r}: expected a number >= 0")
        if not 0 < self.yaw_limit_deg <= 180:
            problems.append(f"yaw_limit_deg {self.yaw_limit_deg!r}: expected a number in (0, 180]")
        if problems:
            error = ValueError(f"protocol {self.name!r}: " + "; ".join(problems))
            error.exit_code = 2  # bad input
            raise error

    def to_dict(self) -> dict:
        return asdict(self)

    def describe(self) -> str:
        """One line: the rules in words."""
        horizon = {"paper_text": "the flight's own limit (1.5x the reference's length, at least +40 steps, at most "
                                 "sim.max_time_s)",
                   "reference": "the branch's duration rounded to whole seconds"}[self.horizon]
        radius = {"success_distance": "the success distance", "goal_radius": "r1"}[self.radius]
        if self.radius_plus_m:
            radius += f" + {self.radius_plus_m:g} m"
        success = {"final_state": f"the final state within {radius}",
                   "first_entry": f"the first state within {radius}"}[self.success]
        fov = {"in_view": "with the target in view", "yaw": f"with |yaw error| <= {self.yaw_limit_deg:g} deg",
               "none": "(field of view not enforced)"}[self.fov]
        collision = {"any": "any collision fails", "before_success": "a collision counts only before (or at) the "
                                                                     "success"}[self.collision]
        settle = "; the window ends once the drone has settled at the goal" if self.settle else ""
        return f"horizon: {horizon}; success: {success} {fov}; {collision}{settle}."


BUILTIN = {
    "paper_text": Protocol("paper_text", horizon="paper_text", success="final_state", collision="any", fov="in_view",
                           radius="success_distance", settle=True,
                           desc="the paper's text, as singer's flights apply it"),
    "reference": Protocol("reference", horizon="reference", success="first_entry", collision="before_success",
                          fov="none", radius="goal_radius", radius_plus_m=0.3,
                          desc="the code that made the paper's numbers"),
}


def resolve(items: Iterable) -> list[Protocol]:
    """Protocols from `evaluate.protocol`'s items: a built-in's name, or a mapping written out.
    Unknown names, malformed mappings and repeated names are bad input (exit 2)."""
    out = []
    for i, item in enumerate(items):
        if isinstance(item, str):
            if item not in BUILTIN:
                error = ValueError(f"evaluate.protocol[{i}] = {item!r}: unknown protocol; built in: "
                                   + ", ".join(BUILTIN) + " (or write one out as a mapping)")
                error.exit_code = 2
                raise error
            out.append(BUILTIN[item])
        elif isinstance(item, Mapping):
            try:
                out.append(Protocol(**dict(item)))
            except TypeError as e:
                error = ValueError(f"evaluate.protocol[{i}]: {e}")
                error.exit_code = 2
                raise error from None
        else:
            error = ValueError(f"evaluate.protocol[{i}] = {item!r}: expected a protocol's name or a mapping")
            error.exit_code = 2
            raise error
    names = [p.name for p in out]
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated or not out:
        error = ValueError("evaluate.protocol: " + (f"{', '.join(repeated)} named twice" if repeated
                                                     else "no protocol"))
        error.exit_code = 2
        raise error
    return out


@dataclass(frozen=True)
class Outcome:
    """A flight judged by a protocol: the outcome (one of OUTCOMES), the state that decided it,
    the distance to the centroid there, and whether the trace decided it (exact)."""

    outcome: str
    step: int
    distance_m: float
    exact: bool = True

    @property
    def success(self) -> bool:
        return self.outcome == "success"

    @property
    def collision(self) -> bool:
        return self.outcome == "collision"


def _first(mask: np.ndarray) -> int | None:
    hits = np.flatnonzero(mask)
    return int(hits[0]) if hits.size else None


def settled_step(trace: Mapping) -> int | None:
    """The first state at which the flight's own settle rule fires (as `Episode` counts it:
    `settle_steps` states in a row after the start, in view, within the success distance and
    slower than the settle speed); None when it never does or the flight had none."""
    need = int(trace["settle_steps"])
    if need <= 0:
        return None
    d = np.asarray(trace["trace_distance_m"], dtype=np.float64)
    good = (np.asarray(trace["trace_in_view"], dtype=bool) & (d <= float(trace["success_distance_m"]))
            & (np.asarray(trace["trace_speed_mps"], dtype=np.float64) < float(trace["settle_speed_mps"])))[1:]
    if good.size == 0:
        return None
    k = np.arange(1, good.size + 1)
    last_bad = np.maximum.accumulate(np.where(good, 0, k))  # the latest state k' <= k that broke the run
    run = k - last_bad
    return _first(run >= need) + 1 if np.any(run >= need) else None


def judge(trace: Mapping, protocol: Protocol) -> Outcome:
    """Judge one flight's trace (a mapping with the `TRACE_COLUMNS`) by `protocol`."""
    d = np.asarray(trace["trace_distance_m"], dtype=np.float64)
    if d.size == 0:
        raise ValueError("judge: an empty trace (a flight has at least its start state)")
    collided = np.asarray(trace["trace_collision"], dtype=bool)
    end = str(trace["trace_end"])
    horizon = int(trace["horizon_steps"] if protocol.horizon == "paper_text" else trace["reference_steps"])
    last = min(horizon, d.size - 1)
    # States the protocol would look at are missing when the flight ended before its horizon for
    # another reason than its own (a collision, the policy's declaration).
    cut = last < horizon and end not in ("collision", "declared")
    stop = last
    settled = False
    if protocol.settle:
        s = settled_step(trace)
        if s is not None and s <= last:
            stop, settled, cut = s, True, False
    window = slice(0, stop + 1)
    base = float(trace["success_distance_m"] if protocol.radius == "success_distance" else trace["goal_radius_m"])
    near = d[window] <= base + protocol.radius_plus_m
    if protocol.fov == "in_view":
        view = np.asarray(trace["trace_in_view"], dtype=bool)[window]
    elif protocol.fov == "yaw":
        view = np.abs(np.asarray(trace["trace_yaw_error_deg"], dtype=np.float64)[window]) <= protocol.yaw_limit_deg
    else:
        view = np.ones(stop + 1, dtype=bool)
    c = _first(collided[window])
    if protocol.success == "final_state":
        # A collision ends the flight, so it always comes before (or at) the final state: both
        # collision rules fail it.
        if c is not None:
            return Outcome("collision", c, float(d[c]))
        if settled:
            return Outcome("success", stop, float(d[stop]))
        ok, seen = bool(near[stop] and view[stop]), bool(view[stop])
        return Outcome("success" if ok else "timeout" if seen else "out_of_sight", stop, float(d[stop]), not cut)
    e = _first(near & view)
    if c is not None and (e is None or c <= e or protocol.collision == "any"):
        return Outcome("collision", c, float(d[c]))  # a tie is a collision
    if e is not None:
        # Under `any`, a later collision in the missing states would still fail it.
        return Outcome("success", e, float(d[e]), not (cut and protocol.collision == "any"))
    return Outcome("out_of_sight" if near.any() else "timeout", stop, float(d[stop]), not cut)


def protocol_named(name: str) -> Protocol:
    """A built-in protocol by name (the training stages' `protocol` settings); unknown: exit 2."""
    return resolve([name])[0]


def judge_flight(result: Mapping, protocol: Protocol) -> Outcome:
    """A flown result (a `singer.learn.jobs.fly_group` dict) judged by `protocol`: from its trace
    when it was flown with one (`PolicyJob.trace`). A flight without a trace can only be judged
    by its own rules, which are `paper_text`'s (its outcome and the step that decided it)."""
    if "trace_end" in result:
        return judge(result, protocol)
    if protocol != BUILTIN["paper_text"]:
        raise ValueError(f"judge_flight: protocol {protocol.name!r} needs the flight's trace; fly the job with "
                         "trace=True")
    return Outcome(str(result["outcome"]), int(result["decided_steps"]), float(result["final_distance"]))


def trace_columns(flight_trace: Mapping, reference_steps: int, goal_radius_m: float) -> dict:
    """The episodes table's `TRACE_COLUMNS` of one flight, from `Episode.trace()` and the job's
    reference horizon and target's goal radius."""
    out = {f"trace_{k}": np.asarray(flight_trace[k]) for k in ("distance_m", "in_view", "yaw_error_deg",
                                                               "clearance_m", "collision", "out_of_bounds",
                                                               "speed_mps")}
    out.update(trace_end=str(flight_trace["end"]), horizon_steps=int(flight_trace["horizon_steps"]),
               reference_steps=int(reference_steps), goal_radius_m=float(goal_radius_m),
               success_distance_m=float(flight_trace["success_distance_m"]),
               settle_steps=int(flight_trace["settle_steps"]), settle_speed_mps=float(flight_trace["settle_speed_mps"]))
    return out


def traces(table) -> list[dict]:
    """Each row's trace (a dict of the `TRACE_COLUMNS`, lists as numpy arrays) of a pyarrow
    Table with those columns, without a Python object per state."""
    missing = [c for c in TRACE_COLUMNS if c not in table.column_names]
    if missing:
        raise ValueError(f"the episodes table has no trace columns {missing}: its flights predate the traces")
    n = table.num_rows
    rows: list[dict] = [{} for _ in range(n)]
    for name in TRACE_LISTS:
        column = table.column(name).combine_chunks()
        offsets = column.offsets.to_numpy()
        values = column.values.to_numpy(zero_copy_only=False)
        for i in range(n):
            rows[i][name] = values[offsets[i]:offsets[i + 1]]
    for name in TRACE_SCALARS:
        for i, value in enumerate(table.column(name).to_pylist()):
            rows[i][name] = value
    return rows


def judged_columns(flight_traces: list[Mapping], protocols: Iterable[Protocol]) -> dict[str, list]:
    """Every flight judged by every protocol: `{f"{column}@{protocol.name}": values}` for the
    `JUDGED_COLUMNS`, protocol by protocol."""
    out: dict[str, list] = {}
    for protocol in protocols:
        judged = [judge(t, protocol) for t in flight_traces]
        suffix = f"@{protocol.name}"
        out["outcome" + suffix] = [j.outcome for j in judged]
        out["success" + suffix] = [j.success for j in judged]
        out["collision" + suffix] = [j.collision for j in judged]
        out["final_distance_m" + suffix] = [j.distance_m for j in judged]
        out["judged_step" + suffix] = [j.step for j in judged]
        out["exact" + suffix] = [j.exact for j in judged]
    return out


def judged_table(table, protocols):
    """A pyarrow episodes table with each flight judged under each protocol: the
    `<column>@<name>` columns of `judged_columns` appended in the protocols' order, and their
    definitions in the schema metadata under PROTOCOLS_KEY (`protocol_definitions` reads them)."""
    import json

    import pyarrow as pa

    protocols = list(protocols)
    types = {"string": pa.string(), "bool": pa.bool_(), "float32": pa.float32(), "int64": pa.int64()}
    for name, values in judged_columns(traces(table), protocols).items():
        table = table.append_column(name, pa.array(values, types[JUDGED_COLUMNS[name.split("@")[0]]]))
    definitions = json.dumps([p.to_dict() for p in protocols], sort_keys=True, separators=(",", ":"))
    return table.replace_schema_metadata({**(table.schema.metadata or {}), PROTOCOLS_KEY: definitions.encode()})


def protocol_definitions(table) -> list[Protocol]:
    """The protocols a judged episodes table was judged under, in order (none: not judged)."""
    import json

    raw = (table.schema.metadata or {}).get(PROTOCOLS_KEY)
    return [Protocol(**d) for d in json.loads(raw)] if raw else []
