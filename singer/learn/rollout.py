"""Closed-loop policy episodes: render -> heatmap -> centroid features -> policy -> dynamics.

DAgger, failure collection and evaluation all fly through `fly_policy`, with the same
perception backend code path as the heatmap stage, so training and deployment cannot drift
apart. With an expert and a reference, every visited state is also labeled with the expert's
command (DAgger); `beta` lets the expert execute some steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class PolicyEpisodeLog:
    times: list = field(default_factory=list)
    states: list = field(default_factory=list)          # observed (possibly noisy) states
    true_states: list = field(default_factory=list)
    policy_cmds: list = field(default_factory=list)
    executed_cmds: list = field(default_factory=list)
    expert_cmds: list = field(default_factory=list)
    history: list = field(default_factory=list)
    rgb: list = field(default_factory=list)
    heatmap: list = field(default_factory=list)         # raw map, uint8
    heatmap_turbo: list = field(default_factory=list)
    centroid: list = field(default_factory=list)        # (b, e, s, confidence)
    in_view: list = field(default_factory=list)
    head_features: list = field(default_factory=list)   # the command head's input, for IQL
    arrival: list = field(default_factory=list)         # arrival probability per step (arrival policies)
    state_in_view: list = field(default_factory=list)   # target in view at each state a command was chosen in
    first_in_view_s: float = float("nan")               # s until the target was first in view (nan: never)
    ever_at_target: bool = False                        # in view inside the success distance at some state
    path_length_m: float = 0.0                          # flown path (true positions, the end included)
    outcome: str = ""
    final_distance: float = float("nan")
    declared: bool = False                              # the policy ended the episode itself
    declared_step: int = -1
    # Commands flown up to the state that decided the outcome: all of them, unless the episode
    # flew on (`Episode.min_steps`). first_in_view_s, ever_at_target and path_length_m cover
    # those states only, so they describe the flight as its outcome saw it.
    decided_steps: int = 0
    trace: dict | None = None                           # Episode.trace(), when asked for

    # Per-step widths of the arrays every episode has, so one that ends before its first step
    # (a start inside an obstacle) still yields well-shaped, empty arrays.
    _ALWAYS = {"times": (), "states": (10,), "true_states": (10,), "policy_cmds": (4,), "executed_cmds": (4,),
               "history": (75,), "centroid": (4,), "in_view": (), "state_in_view": ()}

    def arrays(self) -> dict[str, np.ndarray]:
        out = {}
        for name in ("times", "states", "true_states", "policy_cmds", "executed_cmds", "expert_cmds", "history",
                     "rgb", "heatmap", "heatmap_turbo", "centroid", "in_view", "head_features", "arrival",
                     "state_in_view"):
            values = getattr(self, name)
            if values:
                out[name] = np.asarray(values)
            elif name in self._ALWAYS:
                out[name] = np.zeros((0, *self._ALWAYS[name]), bool if "in_view" in name else np.float64)
        return out


def fly_policy(episode, runtime, backend, query: str, *, expert=None, reference=None, expert_params=None,
               expert_executes=None, keep_images: bool = False, keep_features: bool = False) -> PolicyEpisodeLog:
    """Fly one episode with the policy: `fly_policy_batch` with a batch of one (the same code
    path). Only `runtime.model` is used: the episode keeps its history in the batch runtime,
    not in `runtime`. `expert_executes(step) -> bool` mixes in the expert (beta);
    `expert_params` are the dynamics the labeling expert assumes (the plant's own: privileged)."""
    return fly_policy_batch([episode], runtime.model, backend, [query], expert=expert,
                            references=[reference] if reference is not None else None,
                            expert_params=[expert_params], expert_executes=[expert_executes],
                            keep_images=[keep_images], keep_features=[keep_features])[0]


def forward_rows(active: np.ndarray, floor: int) -> np.ndarray:
    """The rows (sorted indices) the forwards run on this step: the running rows, padded with
    the first finished ones up to `floor` (or the whole batch, if smaller): the fewest rows the
    engine computes with a row's bits independent of the batch (`min_forward_rows` of
    `singer.policy.runtime.TorchPolicyNet` and `singer.policy.onnx_loop.OnnxPolicyNet`). A pure
    function of which rows still run, so results stay a function of batch membership."""
    active = np.asarray(active, bool)
    running = np.flatnonzero(active)
    floor = min(active.size, int(floor))
    if running.size >= floor:
        return running
    return np.sort(np.concatenate([running, np.flatnonzero(~active)[:floor - running.size]]))


def _render_rows(renderer, episodes, true_states: np.ndarray, rows: np.ndarray, need_weights: bool):
    """(rgb (R, H, W, 3) uint8, label weights (R, H, W, L) or None) of the running rows: one
    `render_states` call when the renderer batches, else frame by frame."""
    if renderer is not None and hasattr(renderer, "render_states"):
        batch = renderer.render_states(true_states[rows], labels=need_weights)
        rgb = np.clip(np.rint(batch.rgb * 255.0), 0, 255).astype(np.uint8)  # as Frame.rgb_uint8
        return rgb, (batch.label_weights if need_weights else None)
    frames = [renderer.render_state(true_states[i]) if renderer is not None else episodes[i].observe().frame
              for i in rows]
    rgb = np.stack([f.rgb_uint8() for f in frames])
    return rgb, (np.stack([f.label_weights for f in frames]) if need_weights else None)


def fly_policy_batch(episodes, model, backend, queries, *, renderer=None, expert=None, references=None,
                     expert_params=None, expert_executes=None, keep_images=None, keep_features=None,
                     timings: dict | None = None, arrival_rule=None, search_rule=None,
                     traces: bool = False) -> list[PolicyEpisodeLog]:
    """Fly B episodes in lockstep: per control step one render call for the running drones,
    one heatmap call, one centroid-feature call and one SV-Net forward for the batch, then
    the MPC labels (one warm-started solve per labeled drone) and one compiled step of every
    running drone (`singer.sim.episode.step_batch`: dynamics, collision, line of sight).

    `renderer`: renders the frames (`render_states` for a batch when it has one); None uses
    each episode's own renderer. `references[i]` (or None) is what the expert tracks for row
    i: rows with one, when `expert` is given, are labeled. Lists are per row. A finished
    episode leaves the batch: it is no longer rendered or stepped, and the perception and
    policy forwards drop it once at least the engine's `min_forward_rows` remain
    (`forward_rows`), so no running row's result depends on when the others end. `model`: an
    SVNet (torch) or `singer.policy.onnx_loop.OnnxPolicyNet` (ONNX Runtime); the backend's
    segmenter runs on whichever engine it was built with.
    `timings`, if given, accumulates seconds per part (render, heatmap, features, policy,
    expert, step). `arrival_rule` (a `singer.policy.arrival.ArrivalRule`), for a policy with
    an arrival output: a row whose probability stays above the threshold for the rule's
    consecutive steps declares arrival, and its episode ends there (before that step's
    command is flown). `search_rule` (a `singer.expert.search.SearchRule`): labels follow the
    search convention: while a row has not confirmed its target (in view for the rule's
    frames in a row; a row that starts with it in view is confirmed at once) the label is the
    hold-and-turn command, afterwards the expert tracks the row's reference with its clock
    started at the confirmation. `traces`: each log carries its episode's per-state trace
    (`Episode.trace()`), for judging the flight afterwards.
    """
    import time

    clock = time.perf_counter
    spent = timings if timings is not None else {}
    for part in ("render", "heatmap", "features", "policy", "expert", "step"):
        spent.setdefault(part, 0.0)
    from singer.perception.colormap import turbo
    from singer.perception.features import centroid_features_batch
    from singer.policy.runtime import PolicyBatchRuntime
    from singer.sim.episode import step_batch

    size = len(episodes)
    if size == 0:
        return []
    per_row = lambda values, default: list(values) if values is not None else [default] * size  # noqa: E731
    queries = list(queries)
    references = per_row(references, None)
    expert_params = per_row(expert_params, None)
    expert_executes = per_row(expert_executes, None)
    keep_images = per_row(keep_images, False)
    keep_features = per_row(keep_features, False)
    if not all(len(x) == size for x in (queries, references, expert_params, expert_executes, keep_images, keep_features)):
        raise ValueError(f"fly_policy_batch: every per-row list must have {size} entries")
    labeled = [expert is not None and ref is not None for ref in references]

    runtime = PolicyBatchRuntime(model, size)
    declaration = None
    if arrival_rule is not None:
        from singer.policy.arrival import ArrivalDeclaration

        if not runtime.has_arrival:
            raise ValueError("arrival_rule given, but the policy has no arrival output (config.arrival=False)")
        declaration = ArrivalDeclaration(arrival_rule, size)
    use_centroid = bool(runtime.config.centroid)
    show_heatmap = runtime.config.image_kind == "heatmap"
    logs = [PolicyEpisodeLog() for _ in range(size)]
    observations = [ep.observe() for ep in episodes]
    states = np.stack([o.state for o in observations])
    true_states = np.stack([o.true_state for o in observations])
    ts = np.array([o.t for o in observations])
    for i, o in enumerate(observations):
        runtime.reset(i, o.state, o.t)
    warm = [None] * size
    phases = None
    if search_rule is not None:
        from singer.expert.search import SearchPhase, hold_and_turn_reference

        phases = [SearchPhase(search_rule) for _ in range(size)]
        for i, ep in enumerate(episodes):
            phases[i].reset(bool(ep.log().in_view[-1]), float(ts[i]))
    active = np.array([not ep.done for ep in episodes])
    rgb = weights = heat = feats = colored = None
    while active.any():
        rows = np.flatnonzero(active)
        t0 = clock()
        rgb_rows, weight_rows = _render_rows(renderer, episodes, true_states, rows, backend.needs_label_weights)
        if rgb is None:  # finished rows keep their last frame: the forwards keep their shape
            rgb = np.zeros((size, *rgb_rows.shape[1:]), np.uint8)
            if weight_rows is not None:
                weights = np.zeros((size, *weight_rows.shape[1:]), weight_rows.dtype)
        rgb[rows] = rgb_rows
        if weights is not None:
            weights[rows] = weight_rows
        t1 = clock()
        fwd = forward_rows(active, runtime.min_forward_rows)
        sel = slice(None) if fwd.size == size else fwd  # the whole batch: views, not copies
        heat_fwd = backend.heatmaps_rows(rgb[sel], None if weights is None else weights[sel],
                                         queries if fwd.size == size else [queries[i] for i in fwd])
        t2 = clock()
        feats_fwd = centroid_features_batch(heat_fwd)
        colored_fwd = turbo(heat_fwd)
        if heat is None:
            heat = np.zeros((size, *heat_fwd.shape[1:]), heat_fwd.dtype)
            feats = np.zeros((size, *feats_fwd.shape[1:]), feats_fwd.dtype)
            colored = np.zeros((size, *colored_fwd.shape[1:]), colored_fwd.dtype)
        heat[sel], feats[sel], colored[sel] = heat_fwd, feats_fwd, colored_fwd
        t3 = clock()
        commands, head = runtime.act(colored if show_heatmap else rgb, states, feats[:, :3] if use_centroid else None,
                                     ts, active, rows=fwd)
        t4 = clock()
        spent["render"] += t1 - t0
        spent["heatmap"] += t2 - t1
        spent["features"] += t3 - t2
        spent["policy"] += t4 - t3
        if declaration is not None:
            declared = set(declaration.update(runtime.last_arrival[rows], rows).tolist())
            if declared:
                for i in declared:
                    episodes[i].declare_arrival()  # only ends the flight when its outcome was decided before
                    if episodes[i].declared:
                        logs[i].declared, logs[i].declared_step = True, int(episodes[i].declared_step)
                    active[i] = False
                rows = np.array([i for i in rows if i not in declared], dtype=np.int64)
                if rows.size == 0:
                    break
        if runtime.has_arrival:  # one entry per flown step, aligned with times
            for i in rows:
                logs[i].arrival.append(float(runtime.last_arrival[i]))
        executed_rows = np.empty((len(rows), commands.shape[1]))
        for k, i in enumerate(rows):
            log = logs[i]
            u = commands[i]
            executed = u
            if labeled[i]:
                t5 = clock()
                expert.set_warm_state(warm[i])
                if phases is not None and phases[i].searching:
                    u_expert = expert.command(states[i], hold_and_turn_reference(states[i], search_rule), 0.0,
                                              params=expert_params[i])
                elif phases is not None:
                    u_expert = expert.command(states[i], references[i], float(ts[i]) - phases[i].confirmed_at,
                                              params=expert_params[i])
                else:
                    u_expert = expert.command(states[i], references[i], float(ts[i]), params=expert_params[i])
                warm[i] = expert.warm_state()
                spent["expert"] += clock() - t5
                log.expert_cmds.append(u_expert)
                if expert_executes[i] is not None and expert_executes[i](len(log.times)):
                    executed = u_expert
                    runtime.set_executed_command(i, executed)
            log.times.append(float(ts[i]))
            log.states.append(states[i].copy())
            log.true_states.append(true_states[i].copy())
            log.policy_cmds.append(u)
            log.executed_cmds.append(executed)
            log.history.append(runtime.history_features(i))
            log.centroid.append(feats[i].copy())  # feats is rewritten next step
            if keep_images[i]:
                log.rgb.append(rgb[i].copy())
                log.heatmap.append(np.clip(np.round(heat[i] * 255.0), 0, 255).astype(np.uint8))
                log.heatmap_turbo.append(colored[i].copy())  # a view would pin the whole batch
            if keep_features[i]:
                log.head_features.append(head[i])
            executed_rows[k] = executed
        t6 = clock()
        # One compiled call steps every running drone (dynamics, collision, line of sight).
        infos = step_batch([episodes[i] for i in rows], executed_rows)
        for i, info in zip(rows, infos):
            logs[i].in_view.append(bool(info.target_in_view))
            if phases is not None and phases[i].update(bool(info.target_in_view), float(info.t)):
                warm[i] = None  # the turn's warm start does not fit the reference
            if info.done:
                active[i] = False
            else:
                obs = episodes[i].observe()  # renders only when the episode has its own renderer
                states[i], true_states[i], ts[i] = obs.state, obs.true_state, obs.t
        spent["step"] += clock() - t6
    for log, ep in zip(logs, episodes):
        log.outcome = ep.outcome
        log.final_distance = float(ep.final_distance)
        flown = ep.log()
        log.state_in_view = flown.in_view[:len(log.times)].tolist()
        log.decided_steps = int(ep.decided_step)
        window = slice(0, log.decided_steps + 1)  # the states up to the decision
        in_view, distances = flown.in_view[window], flown.distances[window]
        seen = np.flatnonzero(in_view)
        log.first_in_view_s = float(flown.times[seen[0]]) if seen.size else float("nan")
        log.ever_at_target = bool(np.any(in_view & (distances <= ep.success_distance)))
        log.path_length_m = float(np.linalg.norm(np.diff(flown.states[window, :3], axis=0), axis=1).sum())
        if traces:
            log.trace = ep.trace()
    return logs
