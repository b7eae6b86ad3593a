"""Batched closed-loop flights: a row's result depends on its own episode only."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from singer.learn.rollout import fly_policy, fly_policy_batch
from singer.perception.backend import make_heatmap_backend
from singer.perception.segmenter import build_segmenter
from singer.policy.runtime import PolicyRuntime
from singer.policy.svnet import SVNet, SVNetConfig
from singer.sim import frames
from singer.sim.camera import Camera
from singer.sim.collision import DistanceField
from singer.sim.episode import Episode
from singer.sim.render import SplatRenderer
from singer.sim.room import build_room

WIDTH, HEIGHT = 32, 24


@pytest.fixture(scope="module")
def world():
    torch.manual_seed(0)
    scene = build_room(0, density=0.3)
    field = DistanceField.from_scene(scene)
    camera = Camera.scaled(WIDTH, HEIGHT)
    renderer = SplatRenderer(scene, camera, threads=1)
    backend = make_heatmap_backend("learned", label_names=list(scene.label_names), segmenter=build_segmenter())
    model = SVNet(SVNetConfig(image_size=(WIDTH, HEIGHT))).eval()
    return scene, field, camera, renderer, backend, model


def _episode(world, k: int, max_steps: int = 25, renderer=None, min_steps: int = 0):
    scene, field, camera, _, _, _ = world
    target = scene.targets[k % len(scene.targets)]
    region = np.asarray(scene.start_regions["seen"], dtype=np.float64)
    rng = np.random.default_rng(100 + k)
    position = rng.uniform(region[0], region[1])
    yaw = float(np.arctan2(*(np.asarray(target.centroid) - position)[1::-1]))
    return Episode(scene, target, frames.hover_state(position, yaw), field=field, camera=camera, renderer=renderer,
                   max_steps=max_steps, rng=np.random.default_rng(k), sensor_noise_std=0.02, model_noise_std=0.1,
                   min_steps=min_steps)


def _fly(world, ks, max_steps=None):
    scene, _, _, renderer, backend, model = world
    episodes = [_episode(world, k, **({"max_steps": max_steps[j]} if max_steps else {})) for j, k in enumerate(ks)]
    logs = fly_policy_batch(episodes, model, backend, [e.target.query for e in episodes], renderer=renderer)
    return {k: log for k, log in zip(ks, logs)}


def _same(a, b):
    arrays_a, arrays_b = a.arrays(), b.arrays()
    assert arrays_a.keys() == arrays_b.keys()
    for name in arrays_a:
        np.testing.assert_array_equal(arrays_a[name], arrays_b[name], err_msg=name)
    assert a.outcome == b.outcome and a.final_distance == b.final_distance


def test_a_rows_flight_does_not_depend_on_its_position_or_its_neighbours(world):
    torch.set_num_threads(1)
    first = _fly(world, [0, 1, 2, 3])
    permuted = _fly(world, [3, 1, 0, 2])
    for k in first:
        _same(first[k], permuted[k])
    # Other neighbours of the same batch size, one of which ends far earlier: rows 0 and 1 fly the same.
    other = _fly(world, [0, 1, 7, 8], max_steps=[25, 25, 3, 25])
    for k in (0, 1):
        _same(first[k], other[k])
    assert len(other[7].times) == 3


def test_the_single_episode_api_is_the_batch_of_one(world):
    scene, _, _, renderer, backend, model = world
    torch.set_num_threads(1)
    alone = fly_policy(_episode(world, 2, renderer=renderer), PolicyRuntime(model), backend, scene.targets[2].query)
    batch_of_one = fly_policy_batch([_episode(world, 2)], model, backend, [scene.targets[2].query], renderer=renderer)[0]
    _same(alone, batch_of_one)
    assert len(alone.times) > 1 and alone.outcome in ("success", "collision", "timeout", "out_of_sight")


def test_expert_labels_follow_each_rows_own_warm_start(world):
    """Labeling rows in lockstep with one shared solver gives each row the labels it gets alone
    (the expert executes every step, so the states do not depend on the batch's policy floats)."""
    from singer.expert.mpc import MPCExpert
    from singer.expert.reference import Reference

    scene, _, _, renderer, backend, model = world
    torch.set_num_threads(1)
    expert = MPCExpert(horizon=10)

    def reference_for(episode):
        start = episode.state
        t = np.arange(60) * 0.05
        x = np.repeat(start[None], len(t), axis=0)
        x[:, 0] += 0.3 * t  # a slow straight line forward
        u = np.zeros((len(t), 4))
        return Reference(t=t, x=x, u=u)

    def labeled(ks):
        episodes = [_episode(world, k, max_steps=8) for k in ks]
        logs = fly_policy_batch(episodes, model, backend, [e.target.query for e in episodes], renderer=renderer,
                                expert=expert, references=[reference_for(e) for e in episodes],
                                expert_executes=[lambda step: True] * len(ks))  # the expert flies: no policy floats
        return {k: log for k, log in zip(ks, logs)}

    together = labeled([4, 5])
    alone = labeled([4])
    assert len(together[4].expert_cmds) == len(alone[4].expert_cmds) > 1
    np.testing.assert_array_equal(np.asarray(together[4].expert_cmds), np.asarray(alone[4].expert_cmds))


def test_a_row_that_starts_in_collision_ends_at_once_with_empty_logs(world):
    scene, field, camera, renderer, backend, model = world
    torch.set_num_threads(1)
    target = scene.targets[0]
    crashed = Episode(scene, target, frames.hover_state([1.0, 1.0, -1.0], 0.0), field=field, camera=camera,
                      max_steps=10)  # below the floor: outside the bounds is a collision
    assert crashed.done and crashed.outcome == "collision"
    logs = fly_policy_batch([crashed, _episode(world, 1, max_steps=5)], model, backend,
                            [target.query, scene.targets[1].query], renderer=renderer)
    empty = logs[0].arrays()
    assert logs[0].outcome == "collision"
    assert empty["times"].shape == (0,) and empty["true_states"].shape == (0, 10) and empty["in_view"].dtype == bool
    assert len(logs[1].times) == 5


def _arrival_model(bias: float):
    torch.manual_seed(1)
    model = SVNet(SVNetConfig(image_size=(WIDTH, HEIGHT), arrival=True)).eval()
    with torch.no_grad():
        for p in model.arrival.parameters():
            p.zero_()
        model.arrival[-1].bias.fill_(bias)  # a constant arrival probability sigmoid(bias)
    return model


def test_an_arrival_declaration_ends_the_episode_after_k_steps(world):
    from singer.policy.arrival import ArrivalRule

    scene, _, _, renderer, backend, _ = world
    rule = ArrivalRule(threshold=0.5, consecutive=4)
    sure, never = _arrival_model(3.0), _arrival_model(-3.0)
    ep = _episode(world, 0, max_steps=25)
    log = fly_policy_batch([ep], sure, backend, [ep.target.query], renderer=renderer, arrival_rule=rule)[0]
    # Declared on the 4th look: three commands flown, the fourth never.
    assert log.declared and log.declared_step == 3 and ep.declared and ep.done
    assert len(log.times) == 3 and len(log.arrival) == 3
    assert log.outcome in ("success", "timeout", "out_of_sight")
    ep2 = _episode(world, 0, max_steps=25)
    log2 = fly_policy_batch([ep2], never, backend, [ep2.target.query], renderer=renderer, arrival_rule=rule)[0]
    assert not log2.declared and len(log2.times) == 25
    assert np.allclose(log2.arrival, 1 / (1 + np.exp(3.0)))
    with pytest.raises(ValueError, match="no arrival output"):
        fly_policy_batch([_episode(world, 1)], world[5], backend, ["green clock"], renderer=renderer, arrival_rule=rule)


def test_search_convention_labels_turn_until_the_target_is_confirmed(world):
    """With a search rule, a row that starts with its target behind it is labelled with the
    hold-and-turn command (the rule's yaw rate, hover thrust) until the target has been in
    view for confirm_frames steps, then with the reference-tracking command."""
    from singer.expert.mpc import MPCExpert
    from singer.expert.reference import Reference
    from singer.expert.search import SearchRule

    scene, field, camera, renderer, backend, model = world
    target = scene.target("green clock")
    region = np.asarray(scene.start_regions["seen"], dtype=np.float64)
    position = region.mean(axis=0)
    away = float(np.arctan2(*(position - np.asarray(target.centroid))[1::-1]))  # facing away from the target
    episode = Episode(scene, target, frames.hover_state(position, away), field=field, camera=camera, max_steps=120)
    assert not episode.target_in_view(episode.state)
    t = np.arange(80) * 0.05
    facing = frames.hover_state(position, away + np.pi)  # hold here, facing the target
    reference = Reference(t=t, x=np.repeat(facing[None], len(t), axis=0), u=np.zeros((len(t), 4)))
    rule = SearchRule(yaw_rate=1.0, direction=1, confirm_frames=3)
    log = fly_policy_batch([episode], model, backend, [target.query], renderer=renderer, expert=MPCExpert(horizon=10),
                           references=[reference], expert_executes=[lambda step: True], search_rule=rule)[0]
    cmds = np.asarray(log.expert_cmds)
    seen = np.asarray(log.state_in_view)
    assert seen.any(), "turning in place never brought the target into view"
    first = int(np.argmax(seen))
    # Searching: a positive (counter-clockwise) yaw rate, near the rule's, from the start.
    assert np.all(cmds[1:first, 3] > 0.3)
    # Once confirmed the label tracks the reference (facing the target, close to the heading
    # that found it), so the turn stops.
    confirmed = first + rule.confirm_frames
    assert confirmed + 10 <= len(cmds)
    assert abs(cmds[confirmed + 5:confirmed + 10, 3].mean()) < 0.5 * cmds[1:first, 3].mean()


def test_forward_rows_pads_the_running_rows_with_the_first_finished_ones():
    from singer.learn.rollout import forward_rows

    active = np.zeros(32, bool)
    active[[3, 20, 31]] = True
    rows = forward_rows(active, 16)
    assert rows.size == 16 and np.all(np.diff(rows) > 0)
    assert set(np.flatnonzero(active)) <= set(rows.tolist())
    assert rows.tolist() == sorted([0, 1, 2, 4, 5, 6, 7, 8, 9, 10, 11, 12, 13, 3, 20, 31])
    active[:24] = True
    np.testing.assert_array_equal(forward_rows(active, 16), np.flatnonzero(active))  # enough rows run
    small = np.array([False, True, False, False])
    np.testing.assert_array_equal(forward_rows(small, 16), np.arange(4))  # a batch under the floor keeps its shape


def test_finished_rows_leave_the_forwards_without_changing_the_running_ones(world, monkeypatch):
    from singer.policy.runtime import TorchPolicyNet

    scene, _, _, renderer, backend, model = world
    torch.set_num_threads(1)
    ks = list(range(20))
    lengths = [2 if k % 3 else 25 for k in ks]  # 13 rows end at once, 7 keep flying
    forwarded = []
    real = backend.heatmaps_rows

    def counting(rgb, weights, queries):
        forwarded.append(len(queries))
        return real(rgb, weights, queries)

    monkeypatch.setattr(backend, "heatmaps_rows", counting)

    def fly():
        forwarded.clear()
        episodes = [_episode(world, k, max_steps=n) for k, n in zip(ks, lengths)]
        logs = fly_policy_batch(episodes, model, backend, [e.target.query for e in episodes], renderer=renderer)
        return logs, list(forwarded)

    compact, rows_compact = fly()
    monkeypatch.setattr(TorchPolicyNet, "min_forward_rows", 10**6)  # every step forwards the whole batch
    full, rows_full = fly()
    assert set(rows_full) == {20}
    assert rows_compact[:2] == [20, 20] and set(rows_compact[2:]) == {16}
    for a, b in zip(compact, full):
        _same(a, b)


def test_a_row_flying_on_after_its_decision_keeps_its_decided_columns_and_its_neighbours_bits(world):
    """An evaluation flight flies on after its outcome is decided (Episode.min_steps): the log's
    outcome and the quantities computed over the decided states are the short flight's, the
    trace goes on, and the other rows fly as they do without it."""
    scene, _, _, renderer, backend, model = world
    torch.set_num_threads(1)
    ks = [0, 1, 2, 3]
    short = _fly(world, ks, max_steps=[6, 25, 25, 25])
    episodes = [_episode(world, k, max_steps=6 if k == 0 else 25, min_steps=15 if k == 0 else 0) for k in ks]
    logs = fly_policy_batch(episodes, model, backend, [e.target.query for e in episodes], renderer=renderer,
                            traces=True)
    for k in (1, 2, 3):
        _same(short[k], logs[k])
    on, alone = logs[0], short[0]
    assert on.decided_steps == alone.decided_steps == len(alone.times) == 6
    assert len(on.times) == 15 or episodes[0].ended_by == "collision"
    assert len(on.times) > 6 and on.trace["end"] in ("limit", "collision")
    assert (on.outcome, on.final_distance, on.ever_at_target, on.path_length_m) == (
        alone.outcome, alone.final_distance, alone.ever_at_target, alone.path_length_m)
    assert on.first_in_view_s == alone.first_in_view_s or np.isnan(alone.first_in_view_s)
    np.testing.assert_array_equal(np.asarray(on.true_states)[:6], np.asarray(alone.true_states))
    assert len(on.trace["distance_m"]) == len(on.times) + 1 and alone.trace is None


def test_a_declaration_after_the_decision_ends_the_flight_without_declaring(world):
    from singer.policy.arrival import ArrivalRule

    scene, _, _, renderer, backend, _ = world
    ep = _episode(world, 0, max_steps=2, min_steps=10)
    log = fly_policy_batch([ep], _arrival_model(3.0), backend, [ep.target.query], renderer=renderer,
                           arrival_rule=ArrivalRule(threshold=0.5, consecutive=4), traces=True)[0]
    # Decided at its limit (2 steps), flying on when the policy declares on its 4th look.
    assert not log.declared and log.declared_step == -1 and log.decided_steps == 2
    assert len(log.times) == 3 and ep.ended_by == "declared" and log.trace["end"] == "declared"


def test_onnx_flights_keep_a_rows_bits_without_padding_and_follow_torchs(world):
    """rollout.runtime = onnx: a row flies the same alone, beside others, and beside rows that end
    early (ONNX Runtime computes a row the same at any batch size, so no padding), and its
    commands are torch's up to rounding."""
    from singer.policy.onnx_loop import OnnxPolicyNet, onnx_heatmap_backend

    scene, _, _, renderer, backend, model = world
    torch.set_num_threads(1)
    net, onnx_backend = OnnxPolicyNet(model), onnx_heatmap_backend(backend, WIDTH, HEIGHT)
    assert onnx_backend.runner is not None and onnx_backend.kind == "learned"
    forwarded = []
    real = onnx_backend.heatmaps_rows

    def counting(rgb, weights, queries):
        forwarded.append(len(queries))
        return real(rgb, weights, queries)

    onnx_backend.heatmaps_rows = counting

    def fly(ks, lengths):
        episodes = [_episode(world, k, max_steps=n) for k, n in zip(ks, lengths)]
        logs = fly_policy_batch(episodes, net, onnx_backend, [e.target.query for e in episodes], renderer=renderer)
        return {k: log for k, log in zip(ks, logs)}

    first = fly([0, 1, 2, 3], [25] * 4)
    forwarded.clear()
    other = fly([0, 1, 7, 8], [25, 25, 3, 25])
    assert forwarded[:3] == [4, 4, 4] and forwarded[3] == 3  # the finished row left the forwards at once
    alone = fly([1], [25])
    for k in (0, 1):
        _same(first[k], other[k])
    _same(first[1], alone[1])
    reference = _fly(world, [0, 1, 2, 3])
    for k in (0, 1, 2, 3):
        a, b = first[k].arrays(), reference[k].arrays()
        np.testing.assert_allclose(a["policy_cmds"][0], b["policy_cmds"][0], atol=1e-4)  # the same first observation
        n = min(len(a["true_states"]), len(b["true_states"]))
        np.testing.assert_allclose(a["true_states"][:n, :3], b["true_states"][:n, :3], atol=0.1)
