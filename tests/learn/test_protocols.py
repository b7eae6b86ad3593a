"""Evaluation protocols: the judgement of a trace, where the paper's text and the reference code
disagree, and the proof that the evaluation flights' endings keep every built-in judgement exact."""

from __future__ import annotations

import numpy as np
import pytest

from singer.learn.protocols import (BUILTIN, TRACE_COLUMNS, Outcome, Protocol, judge, judged_columns, resolve,
                                    settled_step)
from singer.sim import frames

PAPER, REFERENCE = BUILTIN["paper_text"], BUILTIN["reference"]


def _trace(distance, *, in_view=True, collision=None, yaw=0.0, speed=0.5, end="limit", horizon=None, reference=None,
           goal_radius=1.6, settle_steps=20, out_of_bounds=None) -> dict:
    """A hand-made trace: one entry per state; scalars broadcast. Defaults: every state in view,
    moving (so nothing settles), no collision, both horizons at the last state."""
    d = np.asarray(distance, dtype=np.float64)
    n = d.size
    full = lambda v, dtype: np.broadcast_to(np.asarray(v, dtype), (n,)).copy()  # noqa: E731
    return {"trace_distance_m": d, "trace_in_view": full(in_view, bool), "trace_yaw_error_deg": full(yaw, float),
            "trace_clearance_m": np.ones(n),
            "trace_collision": full(False if collision is None else collision, bool),
            "trace_out_of_bounds": full(False if out_of_bounds is None else out_of_bounds, bool),
            "trace_speed_mps": full(speed, float), "trace_end": end,
            "horizon_steps": n - 1 if horizon is None else horizon,
            "reference_steps": n - 1 if reference is None else reference, "goal_radius_m": goal_radius,
            "success_distance_m": 2.0, "settle_steps": settle_steps, "settle_speed_mps": 0.2}


def _at(n, *steps):
    mask = np.zeros(n, bool)
    mask[list(steps)] = True
    return mask


# ---- where the rules disagree -----------------------------------------------------------------

def test_reach_then_crash_is_a_success_for_the_reference_and_a_collision_for_the_paper_text():
    d = [4.0, 3.0, 1.8, 1.2, 1.0]
    trace = _trace(d, collision=_at(5, 4), end="collision")
    assert judge(trace, REFERENCE) == Outcome("success", 2, 1.8)  # 1.8 <= r1 + 0.3 = 1.9: the first entry
    assert judge(trace, PAPER) == Outcome("collision", 4, 1.0)


def test_passing_by_facing_away_succeeds_only_where_the_view_is_not_enforced():
    d = [4.0, 2.5, 1.0, 2.5, 4.0]
    trace = _trace(d, in_view=False, yaw=170.0)
    assert judge(trace, REFERENCE).outcome == "success" and judge(trace, REFERENCE).step == 2
    assert judge(trace, PAPER) == Outcome("out_of_sight", 4, 4.0)
    facing = Protocol("facing", horizon="reference", success="first_entry", collision="before_success", fov="yaw",
                      radius="goal_radius", radius_plus_m=0.3)
    assert judge(trace, facing) == Outcome("out_of_sight", 4, 4.0)  # it was near, never facing it
    assert judge(_trace(d, yaw=30.0), facing).success  # inside the 85 deg field of view


def test_ending_near_but_outside_the_view_fails_the_paper_text_only():
    trace = _trace([3.0, 1.5, 1.0], in_view=[True, True, False])
    assert judge(trace, PAPER) == Outcome("out_of_sight", 2, 1.0)
    assert judge(trace, REFERENCE) == Outcome("success", 1, 1.5)
    far = _trace([3.0, 2.5, 2.4])
    assert judge(far, PAPER).outcome == "timeout" and judge(far, REFERENCE).outcome == "timeout"


def test_leaving_the_bounds_is_a_collision_unless_the_goal_came_first():
    # The flight's collision flag includes the bounds (clearance is 0 outside them).
    oob = _at(4, 3)
    out = _trace([3.0, 2.8, 2.6, 2.5], collision=oob, out_of_bounds=oob, end="collision")
    assert judge(out, PAPER).collision and judge(out, REFERENCE).collision
    after_goal = _trace([3.0, 1.5, 2.6, 2.9], collision=oob, out_of_bounds=oob, end="collision")
    assert judge(after_goal, REFERENCE).success and judge(after_goal, PAPER).collision


def test_a_collision_at_the_entry_state_is_a_collision():
    trace = _trace([3.0, 2.5, 1.5], collision=_at(3, 2), end="collision")
    assert judge(trace, REFERENCE) == Outcome("collision", 2, 1.5)
    # Under collision "any" even a collision after the entry fails.
    strict = Protocol("strict", horizon="reference", success="first_entry", collision="any", fov="none",
                      radius="goal_radius", radius_plus_m=0.3)
    later = _trace([3.0, 1.5, 1.0], collision=_at(3, 2), end="collision")
    assert judge(later, REFERENCE).success and judge(later, strict) == Outcome("collision", 2, 1.0)


def test_each_protocol_looks_only_as_far_as_its_horizon():
    # The reference horizon (the branch's duration) ends before the drone arrives; the paper
    # text's longer limit sees it arrive.
    d = np.linspace(5.0, 1.0, 21)
    trace = _trace(d, reference=10, horizon=20)
    assert judge(trace, REFERENCE) == Outcome("timeout", 10, float(d[10]))
    assert judge(trace, PAPER) == Outcome("success", 20, 1.0)


def test_the_paper_texts_window_ends_at_the_settle_so_a_later_crash_does_not_count():
    n = 40
    d = np.full(n, 1.9)
    d[0] = 2.5
    trace = _trace(d, speed=0.05, collision=_at(n, n - 1), end="collision")
    assert settled_step(trace) == 20
    assert judge(trace, PAPER) == Outcome("success", 20, 1.9)
    assert judge(trace, REFERENCE) == Outcome("success", 1, 1.9)


def test_a_declared_flight_is_judged_on_what_it_flew():
    trace = _trace([3.0, 2.0, 1.5], end="declared", horizon=50, reference=40)
    assert judge(trace, PAPER) == Outcome("success", 2, 1.5)
    assert judge(trace, REFERENCE) == Outcome("success", 2, 1.5)
    assert judge(_trace([3.0, 2.9, 2.8], end="declared", horizon=50, reference=40), REFERENCE).exact


def test_a_trace_cut_before_a_protocols_horizon_says_it_is_not_exact():
    # A flight that stopped at its settle (not flown on): the reference radius (1.9 m) was never
    # entered in the states flown, so whether it would have been is unknown.
    d = np.full(25, 1.95)
    trace = _trace(d, speed=0.05, end="settled", reference=60, horizon=100)
    assert judge(trace, PAPER) == Outcome("success", 20, 1.95)
    assert judge(trace, REFERENCE) == Outcome("timeout", 24, 1.95, exact=False)
    d[22] = 1.85  # entered before the cut: decided
    assert judge(_trace(d, speed=0.05, end="settled", reference=60, horizon=100), REFERENCE).exact


def test_a_start_in_collision_is_a_collision_for_every_protocol():
    trace = _trace([1.0], collision=True, end="collision", horizon=80, reference=60)
    assert all(judge(trace, p) == Outcome("collision", 0, 1.0) for p in BUILTIN.values())


def test_judged_columns_name_each_protocols_columns_after_it():
    traces = [_trace([3.0, 1.5, 1.0], in_view=[True, True, False]), _trace([3.0, 2.5])]
    columns = judged_columns(traces, [PAPER, REFERENCE])
    assert columns["outcome@paper_text"] == ["out_of_sight", "timeout"]
    assert columns["success@reference"] == [True, False] and columns["judged_step@reference"] == [1, 1]
    assert columns["exact@reference"] == [True, True]
    assert set(columns) == {f"{c}@{p}" for c in ("outcome", "success", "collision", "final_distance_m",
                                                 "judged_step", "exact") for p in ("paper_text", "reference")}
    assert set(TRACE_COLUMNS) <= set(traces[0])


def test_protocols_resolve_from_names_and_mappings_and_bad_ones_exit_2():
    written = {"name": "wide", "horizon": "reference", "success": "first_entry", "collision": "before_success",
               "fov": "none", "radius": "goal_radius", "radius_plus_m": 1.0}
    assert [p.name for p in resolve(["paper_text", "reference", written])] == ["paper_text", "reference", "wide"]
    for bad, match in ((["refrence"], "unknown protocol"), (["reference", "reference"], "named twice"),
                       ([{**written, "fov": "sideways"}], "fov 'sideways'"), ([{**written, "nosuch": 1}], "nosuch"),
                       ([], "no protocol"), ([{**written, "name": "a b"}], "name 'a b'")):
        with pytest.raises(ValueError, match=match) as error:
            resolve(bad)
        assert error.value.exit_code == 2
    assert "r1 + 0.3 m" in REFERENCE.describe() and "settled" in PAPER.describe()


def test_the_schema_knows_every_rule_and_built_in_protocol():
    import typing

    from singer import schema
    from singer.learn import protocols

    hints = typing.get_type_hints(schema.Protocol)
    for key, allowed in (("horizon", protocols.HORIZONS), ("success", protocols.SUCCESS_RULES),
                         ("collision", protocols.COLLISION_RULES), ("fov", protocols.FOV_RULES),
                         ("radius", protocols.RADII)):
        assert typing.get_args(hints[key]) == allowed, key
    assert typing.get_args(schema.BuiltinProtocol) == tuple(protocols.BUILTIN)


# ---- exactness: the evaluation flights' endings against flights with no early ending ----------
# Flights flown open loop (a fixed command per step), once as an evaluation flight (the settle
# ending, the paper-text limit, flying on to the reference horizon) and once without any early
# ending but a collision, for as long as the longer horizon. Each built-in protocol must judge
# both the same; the paper text's judgement must be the evaluation flight's own outcome.

BOUNDS = np.array([[0.0, 0.0, 0.0], [8.0, 6.0, 3.0]])
CENTROID = np.array([6.0, 3.0, 1.5])
HOVER = np.array([frames.HOVER_THRUST, 0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def world():
    from singer.sim.camera import Camera
    from singer.sim.collision import DistanceField
    from singer.sim.scene import Scene, Target

    rng = np.random.default_rng(0)
    d = rng.normal(size=(400, 3))
    target = CENTROID + 0.15 * d / np.linalg.norm(d, axis=1, keepdims=True)
    ys, zs = np.meshgrid(np.arange(2.5, 3.5, 0.03), np.arange(0.5, 2.5, 0.03))
    panel = np.stack([np.full(ys.size, 3.0), ys.ravel(), zs.ravel()], axis=1)
    means = np.vstack([target, panel]).astype(np.float32)
    n = means.shape[0]
    labels = np.concatenate([np.zeros(len(target)), np.ones(len(panel))]).astype(np.int32)
    # r1 = 1.6 as around the room's clock: the reference radius, 1.9 m, is inside the 2 m of the text.
    scene = Scene(means=means, log_scales=np.full((n, 3), np.log(0.03), np.float32),
                  quats=np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)),
                  opacity_logits=np.full(n, 4.0, np.float32), sh=np.zeros((n, 1, 3), np.float32), labels=labels,
                  label_names=["green clock", "panel"], bounds=BOUNDS,
                  targets=[Target("green clock", 0, CENTROID, r1=1.6, r2=0.3)])
    field = DistanceField.from_points(means.astype(np.float64), BOUNDS, voxel=0.05)
    return scene, field, Camera.scaled(64, 36)


def _trace_of(ep, reference_steps, *, horizon=None, settle_steps=None):
    from singer.learn.protocols import trace_columns

    columns = trace_columns(ep.trace(), reference_steps, float(ep.target.r1))
    if horizon is not None:  # the no-early-ending flight stands in for a flight with these rules
        columns.update(horizon_steps=horizon, settle_steps=settle_steps)
    return columns


def _fly_both(world, start, commands, horizon, reference_steps):
    """(evaluation flight, its trace, the trace of the flight without early endings)."""
    from singer.sim.episode import Episode

    scene, field, camera = world
    common = dict(field=field, camera=camera, settle_speed=0.2)
    ev = Episode(scene, scene.targets[0], start, max_steps=horizon, settle_steps=frames.CONTROL_HZ,
                 min_steps=reference_steps, **common)
    full = Episode(scene, scene.targets[0], start, max_steps=max(horizon, reference_steps), settle_steps=None,
                   **common)
    for ep in (ev, full):
        while not ep.done:
            ep.step(commands[ep.step_count])
    return ev, _trace_of(ev, reference_steps), _trace_of(full, reference_steps, horizon=horizon,
                                                         settle_steps=frames.CONTROL_HZ)


def _facing(position, velocity=(0.0, 0.0, 0.0)):
    d = CENTROID - np.asarray(position)
    state = frames.hover_state(position, yaw=float(np.arctan2(d[1], d[0])))
    state[3:6] = velocity
    return state


def _check_exact(ev, flown, full):
    for protocol in BUILTIN.values():
        a, b = judge(flown, protocol), judge(full, protocol)
        assert a.exact and b.exact, protocol.name
        assert (a.outcome, a.step) == (b.outcome, b.step), (protocol.name, a, b)
    paper = judge(flown, PAPER)
    assert paper.outcome == ev.outcome and paper.step == ev.decided_step and paper.distance_m == ev.final_distance


def test_a_settle_inside_2_m_but_outside_r1_plus_0_3_flies_on_to_the_reference_horizon(world):
    # Settled at 1.95 m (paper text: success after 1 s), drifting in at 4 cm/s: the reference radius
    # (1.9 m) is entered after the settle, so ending the flight there would have cut that entry off.
    direction = (CENTROID - [4.05, 3.0, 1.5]) / np.linalg.norm(CENTROID - [4.05, 3.0, 1.5])
    start = _facing([4.05, 3.0, 1.5], 0.04 * direction)
    commands = np.tile(HOVER, (200, 1))
    ev, flown, full = _fly_both(world, start, commands, horizon=120, reference_steps=80)
    assert ev.outcome == "success" and ev.decided_step == 20 and ev.step_count == 80  # flew on
    reference = judge(flown, REFERENCE)
    assert reference.success and reference.step > 20
    _check_exact(ev, flown, full)
    # Without flying on, the settle would have ended the flight before the entry: not exact.
    cut = {**flown, **{k: v[:21] for k, v in flown.items() if k.startswith("trace_") and k != "trace_end"},
           "trace_end": "settled"}
    assert not judge(cut, REFERENCE).exact


def test_reach_then_crash_is_exact_under_both_protocols(world):
    start = _facing([4.4, 3.0, 1.5], (-1.5, 0.0, 0.0))  # 1.6 m from the target, backing into the panel
    ev, flown, full = _fly_both(world, start, np.tile(HOVER, (200, 1)), horizon=120, reference_steps=80)
    assert ev.outcome == "collision" and judge(flown, REFERENCE).success
    _check_exact(ev, flown, full)


def test_a_paper_text_limit_shorter_than_the_reference_horizon_flies_on(world):
    # sim.max_time_s caps the paper-text limit below a long branch's rounded duration.
    start = _facing([1.0, 1.0, 1.5], (0.6, 0.24, 0.0))
    ev, flown, full = _fly_both(world, start, np.tile(HOVER, (200, 1)), horizon=40, reference_steps=60)
    assert ev.decided_step == 40 and ev.step_count == 60 and ev.ended_by == "limit"
    _check_exact(ev, flown, full)


@pytest.mark.parametrize("seed", range(16))
def test_random_flights_are_judged_the_same_with_and_without_the_early_endings(world, seed):
    # Starts 1.2-3.2 m in front of the target, slow, wobbling around hover: among these 16 some
    # settle (and fly on), some time out, drift out of view, hit the panel or the bounds, some
    # start in it, some collide after their decision; both horizons take either order.
    rng = np.random.default_rng(seed)
    r, a = rng.uniform(1.2, 3.2), rng.uniform(0.6 * np.pi, 1.4 * np.pi)
    start = _facing(CENTROID + [r * np.cos(a), r * np.sin(a), rng.uniform(-0.4, 0.4)], rng.uniform(-0.15, 0.15, 3))
    commands = HOVER + np.cumsum(rng.normal(0.0, [0.0005, 0.01, 0.01, 0.02], size=(200, 4)), axis=0) * 0.3
    horizon, reference_steps = int(rng.integers(30, 120)), int(rng.integers(20, 120))
    ev, flown, full = _fly_both(world, start, commands, horizon=horizon, reference_steps=reference_steps)
    _check_exact(ev, flown, full)


def test_a_flight_is_judged_by_its_trace_and_one_without_can_only_be_paper_text():
    from singer.learn.protocols import judge_flight, protocol_named

    distance = np.linspace(5.0, 1.0, 21)
    crashed = _trace(distance, collision=_at(21, 20), end="collision")
    assert judge_flight(crashed, protocol_named("reference")).outcome == "success"  # entered before the crash
    assert judge_flight(crashed, protocol_named("paper_text")).outcome == "collision"
    untraced = {"outcome": "timeout", "decided_steps": 30, "final_distance": 2.5}
    assert judge_flight(untraced, BUILTIN["paper_text"]) == Outcome("timeout", 30, 2.5)
    with pytest.raises(ValueError, match="needs the flight's trace"):
        judge_flight(untraced, BUILTIN["reference"])
    with pytest.raises(ValueError, match="unknown protocol") as error:
        protocol_named("lenient")
    assert error.value.exit_code == 2
