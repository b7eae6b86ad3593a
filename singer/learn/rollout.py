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
    outcome: str = ""
    final_distance: float = float("nan")

    def arrays(self) -> dict[str, np.ndarray]:
        out = {}
        for name in ("times", "states", "true_states", "policy_cmds", "executed_cmds", "expert_cmds", "history",
                     "rgb", "heatmap", "heatmap_turbo", "centroid", "in_view", "head_features"):
            values = getattr(self, name)
            if values:
                out[name] = np.asarray(values)
        return out


def fly_policy(episode, runtime, backend, query: str, *, expert=None, reference=None, expert_params=None,
               expert_executes=None, keep_images: bool = False, keep_features: bool = False) -> PolicyEpisodeLog:
    """Fly one episode with the policy. `expert_executes(step) -> bool` mixes in the expert (beta).

    `expert_params` are the dynamics the labeling expert assumes (the plant's own: privileged).
    """
    from singer.perception.colormap import turbo
    from singer.perception.features import centroid_features_batch

    use_centroid = bool(runtime.config.centroid)
    show_heatmap = runtime.config.image_kind == "heatmap"
    log = PolicyEpisodeLog()
    obs = episode.observe()
    runtime.reset(obs.state, obs.t)
    if expert is not None:
        expert.reset()
    while True:
        frame = obs.frame
        rgb = frame.rgb_uint8()
        weights = frame.label_weights[None] if backend.needs_label_weights else None
        heat = backend.heatmaps(rgb[None], weights, query)[0]
        feats = centroid_features_batch(heat[None])[0]
        colored = turbo(heat)
        image = colored if show_heatmap else rgb
        u = runtime.act(image, obs.state, feats[:3] if use_centroid else None, obs.t)
        executed = u
        if expert is not None:
            u_expert = expert.command(obs.state, reference, obs.t, params=expert_params)
            log.expert_cmds.append(u_expert)
            if expert_executes is not None and expert_executes(len(log.times)):
                executed = u_expert
                runtime.set_executed_command(executed)
        log.times.append(obs.t)
        log.states.append(obs.state)
        log.true_states.append(obs.true_state)
        log.policy_cmds.append(u)
        log.executed_cmds.append(executed)
        log.history.append(runtime.history_features())
        log.centroid.append(feats)
        if keep_images:
            log.rgb.append(rgb)
            log.heatmap.append(np.clip(np.round(heat * 255.0), 0, 255).astype(np.uint8))
            log.heatmap_turbo.append(colored)
        if keep_features:
            log.head_features.append(runtime.last_features)
        info = episode.step(executed)
        log.in_view.append(bool(info.target_in_view))
        if info.done:
            break
        obs = episode.observe()
    log.outcome = episode.outcome
    log.final_distance = float(episode.final_distance)
    return log
