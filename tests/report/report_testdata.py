"""Small constructed evaluation data for the report tests, with hand-countable outcomes.

A uniquely named module (not conftest) so that importing it cannot pick up another
folder's conftest."""

import numpy as np
import pyarrow as pa

EPISODE_SCHEMA = pa.schema([
    ("policy", pa.string()), ("regime", pa.string()), ("perception", pa.string()),
    ("query", pa.string()), ("episode", pa.int32()), ("branch_id", pa.int32()),
    ("outcome", pa.string()), ("success", pa.bool_()), ("collision", pa.bool_()),
    ("final_distance_m", pa.float32()), ("steps", pa.int32()),
    ("traj_pos_m", pa.list_(pa.float32())),
])


def make_episodes(spec):
    """spec: list of (policy, regime, perception, query, [outcomes...], [distances...])."""
    rows = []
    for policy, regime, perception, query, outcomes, distances in spec:
        for k, (outcome, dist) in enumerate(zip(outcomes, distances, strict=True)):
            # A short straight path from a start that depends on the episode, toward (4, 3).
            start = np.array([0.5 + 0.3 * k, 0.5 + 0.2 * (k % 3), 1.0])
            end = np.array([4.0 - dist * 0.5, 3.0, 1.0])
            traj = np.linspace(start, end, 6).astype(np.float32)
            rows.append({
                "policy": policy, "regime": regime, "perception": perception, "query": query,
                "episode": k, "branch_id": k % 4, "outcome": outcome,
                "success": outcome == "success", "collision": outcome == "collision",
                "final_distance_m": float(dist), "steps": 6, "traj_pos_m": traj.ravel().tolist(),
            })
    return pa.Table.from_pylist(rows, schema=EPISODE_SCHEMA)


S, C, O, T = "success", "collision", "out_of_sight", "timeout"

# Hand counts (learned backend "segmenter"):
#   bc@plain seen:        clock S C O T S (2/5 success, 1/5 collision), distances 1,3,5,7,1 -> mean 3.4
#   bc@centroid seen:     clock S S S C, boxes S T  -> 4/6 success, 1/6 collision
#   dagger@centroid seen: clock S S S S, boxes S C  -> 5/6 success, 1/6 collision
#   dagger@centroid hard: S C C T -> 1/4; iql@full hard: S S C T -> 2/4
#   dagger@centroid unseen: clock S S O, boxes S; with "similarity": clock S S S, boxes S
#   dagger@plain and iql@head are absent.
SPEC = [
    ("bc@plain", "seen", "segmenter", "green clock", [S, C, O, T, S], [1, 3, 5, 7, 1]),
    ("bc@centroid", "seen", "segmenter", "green clock", [S, S, S, C], [1, 1, 1, 2]),
    ("bc@centroid", "seen", "segmenter", "cardboard boxes", [S, T], [1, 4]),
    ("dagger@centroid", "seen", "segmenter", "green clock", [S, S, S, S], [1, 1, 1, 1]),
    ("dagger@centroid", "seen", "segmenter", "cardboard boxes", [S, C], [1, 2]),
    ("dagger@centroid", "hard", "segmenter", "green clock", [S, C, C, T], [1, 2, 2, 6]),
    ("iql@full", "hard", "segmenter", "green clock", [S, S, C, T], [1, 1, 2, 6]),
    ("dagger@centroid", "unseen", "segmenter", "green clock", [S, S, O], [1, 1, 5]),
    ("dagger@centroid", "unseen", "segmenter", "cardboard boxes", [S], [1]),
    ("iql@full", "unseen", "segmenter", "green clock", [S, O, O], [1, 4, 5]),
    ("dagger@centroid", "seen", "similarity", "green clock", [S, S, S, S], [1, 1, 1, 1]),
    ("dagger@centroid", "seen", "similarity", "cardboard boxes", [S, S], [1, 1]),
    ("dagger@centroid", "unseen", "similarity", "green clock", [S, S, S], [1, 1, 1]),
    ("dagger@centroid", "unseen", "similarity", "cardboard boxes", [S], [1]),
]


def make_rounds():
    rows = []
    for variant, success in (("plain", [0.3, 0.4, 0.5, 0.45]), ("centroid", [0.6, 0.8, 0.9, 0.85])):
        best = int(np.argmax(success))
        for r, v in enumerate(success):
            rows.append({"variant": variant, "round": r, "samples": 100 * (r + 1), "val_success": v,
                         "val_collision": 0.1 + 0.02 * r, "train_loss": 1.0 / (r + 1),
                         "val_loss": 1.2 / (r + 1), "chosen": r == best})
    return pa.Table.from_pylist(rows)


def make_curves():
    rows = []
    for variant in ("plain", "centroid"):
        for phase in ("history", "command"):
            for epoch in range(5):
                rows.append({"variant": variant, "phase": phase, "epoch": epoch,
                             "train_loss": 1.0 / (epoch + 1), "val_loss": 1.1 / (epoch + 1) + 0.05})
    return pa.Table.from_pylist(rows)




class StudyCtx:
    """What `singer study` hands an aggregate (`singer.pipeline.study.StudyContext`), over
    episode tables written by a test: {member: path}; overrides default to seed=<index>."""

    def __init__(self, tmp_path, inputs, params, overrides=None, name="t"):
        import logging

        self.name, self.params, self.members = name, params, list(inputs)
        self.overrides = overrides or {m: [f"seed={i}"] for i, m in enumerate(inputs)}
        self._inputs, self._dir = inputs, tmp_path / "out"
        self._dir.mkdir()
        self.log, self.summary = logging.getLogger(name), {}

    def input(self, member, dep):
        assert dep == "evaluate.episodes"
        return self._inputs[member]

    def output(self, name):
        return self._dir / name


def judged_as(episodes, **protocols):
    """`episodes` with `<column>@<name>` columns per protocol, as the evaluate stage writes them:
    each protocol's value is a function (row -> (outcome, distance)) of the flight's own row."""
    rows = episodes.to_pylist()
    for name, rule in protocols.items():
        for row in rows:
            outcome, distance = rule(row)
            row.update({f"outcome@{name}": outcome, f"success@{name}": outcome == "success",
                        f"collision@{name}": outcome == "collision", f"final_distance_m@{name}": float(distance),
                        f"exact@{name}": True})
    return pa.Table.from_pylist(rows)


def as_flown(row):
    return row["outcome"], row["final_distance_m"]


def reached_then_crashed(row):
    """The reference code's view of this data: every collision of bc@plain came after the goal."""
    if row["policy"] == "bc@plain" and row["outcome"] == "collision":
        return "success", 1.9
    return row["outcome"], row["final_distance_m"]
