"""failures: the hard branches where the centroid DAgger policy fails, as an offline dataset.

The policy flies every training branch from a perturbed start; the branches it fails are
the hard ones (at most `max_hard`). On each, the pilot episode is kept, and the expert
flies the same start while the policy watches, so both episodes carry the policy's own
input features at every step. Rewards follow the paper's eq. 3.
"""

from __future__ import annotations

import json

import numpy as np

from dataclasses import replace

from singer.learn.jobs import references_by_branch, rollout_jobs
from stages.common import write_table
from stages.flights import fly, job_base

SUCCESS_REWARD = 1000.0
COLLISION_REWARD = -1000.0


def step_rewards(in_view: np.ndarray, outcome: str) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 3: -1 + 0.5 v per step, +1000 / -1000 at a success / collision end; terminal flags.

    Every episode's last step is terminal: a timeout has no successor state in the log to
    bootstrap from.
    """
    rewards = -1.0 + 0.5 * np.asarray(in_view, dtype=np.float64)
    if outcome == "success":
        rewards[-1] = SUCCESS_REWARD
    elif outcome == "collision":
        rewards[-1] = COLLISION_REWARD
    terminals = np.zeros(len(rewards), bool)
    terminals[-1] = True
    return rewards, terminals


PER_STEP = ("times", "in_view", "head_features", "executed_cmds")


def judged_episode(result: dict, protocol) -> dict:
    """A flown episode as `protocol` judges it: its outcome, and its steps cut at the state that
    decided it (a traced flight flies on to the reference horizon; the reference code's
    episode ends at the first goal entry or the collision, where eq. 3's terminal reward goes)."""
    from singer.learn.protocols import judge_flight

    judged = judge_flight(result, protocol)
    out = dict(result, outcome=judged.outcome)
    if "trace_end" in result:
        for name in PER_STEP:
            if name in out:
                out[name] = out[name][: judged.step]
    return out


def run(ctx):
    from singer.learn.protocols import BUILTIN, protocol_named

    cfg = ctx.cfg.failures
    refs = references_by_branch(ctx.input("expert.trajectories"))
    base = job_base(ctx, str(ctx.cfg.perception.eval_backend), ctx.input("dagger@centroid.weights"),
                    ctx.input("dagger@centroid.config"))
    protocol = protocol_named(str(cfg.protocol))
    # A flight's own outcome is paper_text's; any other protocol judges the flight's trace.
    traced = protocol != BUILTIN["paper_text"]
    jobs = rollout_jobs(base, refs, len(refs), "failures", ctx.seed, 0, label=False, keep_features=True,
                        trace=traced)
    pilots = [judged_episode(res, protocol) for res in fly(ctx, jobs, "pilot episodes")]
    failed = [i for i, res in enumerate(pilots) if res["outcome"] != "success"]
    hard = failed[: int(cfg.max_hard)]
    # The expert on the same starts: it executes every step, the policy only observes.
    experts = [judged_episode(res, protocol)
               for res in fly(ctx, [replace(jobs[i], label=True, beta=1.0) for i in hard], "expert episodes")]

    cols = {k: [] for k in ("episode", "source", "branch_id", "query", "step", "reward", "terminal", "outcome")}
    arrays = {"obs": [], "action": [], "next_obs": []}
    episode = 0
    for source, indices, results in (("pilot", hard, [pilots[i] for i in hard]), ("expert", hard, experts)):
        for i, res in zip(indices, results):
            if len(res["times"]) == 0:
                continue  # started in collision: no transition to learn from
            feats = res["head_features"].astype(np.float32)
            n = len(feats)
            rewards, terminals = step_rewards(res["in_view"], res["outcome"])
            cols["episode"] += [episode] * n
            cols["source"] += [source] * n
            cols["branch_id"] += [jobs[i].branch_id] * n
            cols["query"] += [jobs[i].query] * n
            cols["step"] += list(range(n))
            cols["reward"] += rewards.tolist()
            cols["terminal"] += terminals.tolist()
            cols["outcome"] += [res["outcome"]] * n
            arrays["obs"].append(feats)
            arrays["action"].append(res["executed_cmds"].astype(np.float32))
            arrays["next_obs"].append(np.concatenate([feats[1:], feats[-1:]]))
            episode += 1
    if not hard:
        ctx.log.warning("the policy failed no training branch: the offline dataset is empty")
    out = dict(cols)
    width = next((p["head_features"].shape[1] for p in pilots if "head_features" in p), 0)
    for name, parts in arrays.items():
        out[name] = np.concatenate(parts) if parts else np.zeros((0, width if name != "action" else 4), np.float32)
    write_table(ctx.output("offline"), out)
    hard_branches = [{"branch_id": jobs[i].branch_id, "identity": list(jobs[i].identity), "query": jobs[i].query,
                      "pilot_outcome": pilots[i]["outcome"]} for i in hard]
    ctx.output("hard").write_text(json.dumps(hard_branches, sort_keys=True, indent=1))
    outcomes = [pilots[i]["outcome"] for i in hard]
    ctx.summary.update(branches=len(jobs), failed=len(failed), hard=len(hard),
                       pilot_success=sum(r["outcome"] == "success" for r in pilots) / max(1, len(pilots)),
                       hard_outcomes={o: outcomes.count(o) for o in sorted(set(outcomes))},
                       expert_success_on_hard=sum(r["outcome"] == "success" for r in experts) / max(1, len(experts)))
