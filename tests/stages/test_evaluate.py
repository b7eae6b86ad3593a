"""evaluate: the merged episodes table keeps the row order of one stage flying every policy,
and the bytes: list columns keep Arrow's child name through the Parquet round trip."""

import pyarrow as pa
import pyarrow.parquet as pq

from stages.evaluate import PARTS, merged_episodes


def _episodes(rows):
    return pa.table({"policy": [r[0] for r in rows], "regime": [r[1] for r in rows],
                     "perception": [r[2] for r in rows], "episode": list(range(len(rows)))})


def test_the_parts_come_in_the_paper_tables_order():
    assert PARTS == ("eval_bc@plain", "eval_dagger@plain", "eval_bc@centroid", "eval_dagger@centroid",
                     "eval_iql@full", "eval_iql@head", "eval_dagger@verify", "eval_verify", "eval_oracle")


def test_the_merged_table_keeps_the_parts_in_order_and_drops_empty_ones():
    bc = _episodes([("bc@plain", "seen", "learned")])
    dagger = _episodes([("dagger@centroid", "seen", "learned"), ("dagger@centroid", "hard", "learned")])
    full = _episodes([("iql@full", "unseen", "learned")])
    oracle = _episodes([("dagger@centroid", "seen", "similarity")])
    merged = merged_episodes([bc, dagger, full, dagger.slice(0, 0), oracle])
    assert merged.column("policy").to_pylist() == ["bc@plain", "dagger@centroid", "dagger@centroid", "iql@full",
                                                   "dagger@centroid"]
    assert merged.column("perception").to_pylist()[-1] == "similarity"
    assert merged_episodes([bc]).equals(bc)
    assert merged_episodes([bc.slice(0, 0)]).num_rows == 0  # nothing flown: an empty table, not an error


def test_a_parquet_round_trip_merges_to_the_bytes_written_at_once(tmp_path):
    rows = {"policy": ["bc@plain", "iql@full"], "regime": ["seen", "unseen"], "perception": ["learned"] * 2,
            "traj_pos_m": pa.array([[1.0, 2.0], [3.0]], pa.list_(pa.float32()))}
    whole = pa.table(rows)
    pq.write_table(whole, tmp_path / "whole.parquet", compression="zstd")
    pq.write_table(whole.slice(0, 1), tmp_path / "main.parquet")
    pq.write_table(whole.slice(1), tmp_path / "iql.parquet")
    main, iql = pq.read_table(tmp_path / "main.parquet"), pq.read_table(tmp_path / "iql.parquet")
    assert main.schema.field("traj_pos_m").type.value_field.name == "element"  # what the round trip does
    merged = merged_episodes([main, iql])
    pq.write_table(merged, tmp_path / "merged.parquet", compression="zstd")
    assert (tmp_path / "merged.parquet").read_bytes() == (tmp_path / "whole.parquet").read_bytes()


def _flown(outcomes):
    """A flights table (as an eval stage writes it) with hand-made traces: 'success' ends within
    1.5 m in view, 'collision' hits at its last state after entering 1.5 m."""
    import numpy as np

    from singer.learn.evaluation import EpisodeTable
    from singer.learn.protocols import TRACE_COLUMNS

    table = EpisodeTable()
    rows = table.rows
    for i, outcome in enumerate(outcomes):
        n = 30
        d = np.linspace(4.0, 1.5, n)
        values = {"policy": "bc@plain", "regime": "seen", "perception": "learned", "query": "q", "episode": i,
                  "branch_id": i, "outcome": outcome, "success": outcome == "success",
                  "collision": outcome == "collision", "final_distance_m": float(d[-1]), "steps": n - 1,
                  "traj_pos_m": [0.0] * 3, "declared": False, "declared_at_target": False, "ever_at_target": True,
                  "path_length_m": 1.0, "shortest_path_m": 1.0, "first_in_view_s": 0.0,
                  "trace_distance_m": d, "trace_in_view": np.ones(n, bool), "trace_yaw_error_deg": np.zeros(n),
                  "trace_clearance_m": np.ones(n), "trace_collision": np.arange(n) == (n - 1 if outcome == "collision"
                                                                                      else n),
                  "trace_out_of_bounds": np.zeros(n, bool), "trace_speed_mps": np.ones(n),
                  "trace_end": "collision" if outcome == "collision" else "limit", "horizon_steps": n - 1,
                  "reference_steps": n - 1, "goal_radius_m": 1.6, "success_distance_m": 2.0, "settle_steps": 20,
                  "settle_speed_mps": 0.2}
        assert set(values) == set(rows) and set(TRACE_COLUMNS) <= set(values)
        for k, v in values.items():
            rows[k].append(v)
    return pa.table(table.columns())


def test_the_merged_table_is_judged_under_each_protocol_with_their_definitions_attached():
    from singer.learn.protocols import BUILTIN, judged_table, protocol_definitions

    flights = _flown(["success", "collision"])
    judged = judged_table(merged_episodes([flights]), BUILTIN.values())
    assert judged.column_names[:flights.num_columns] == flights.column_names
    assert judged.column("success@paper_text").to_pylist() == judged.column("success").to_pylist() == [True, False]
    assert judged.column("outcome@reference").to_pylist() == ["success", "success"]  # reached, then crashed
    assert judged.column("collision@paper_text").to_pylist() == [False, True]
    assert judged.schema.field("final_distance_m@reference").type == pa.float32()
    assert all(judged.column("exact@reference").to_pylist())
    assert protocol_definitions(judged) == list(BUILTIN.values())
    assert protocol_definitions(flights) == []


def test_no_flying_stage_reads_the_protocols():
    """A protocol added or switched recomputes evaluate and what reads it, never a flight."""
    from pathlib import Path

    from singer.pipeline.spec import load_spec

    spec = load_spec(Path(__file__).resolve().parents[2], check_imports=False)
    for name, stage in spec.stages.items():  # variants expanded, each with its own params
        reads = [p for p in stage.params if p in ("evaluate", "evaluate.protocol") or p.startswith("evaluate.protocol.")]
        assert (name == "evaluate") == bool(reads), (name, reads)
