"""evaluate: the merged episodes table keeps the row order of one stage flying every policy,
and the bytes: list columns keep Arrow's child name through the Parquet round trip."""

import pyarrow as pa
import pyarrow.parquet as pq

from stages.evaluate import merged_episodes


def _episodes(rows):
    return pa.table({"policy": [r[0] for r in rows], "regime": [r[1] for r in rows],
                     "perception": [r[2] for r in rows], "episode": list(range(len(rows)))})


def test_the_merged_table_puts_iql_after_the_table1_rows_and_before_the_rest():
    main = _episodes([("bc@plain", "seen", "learned"), ("dagger@centroid", "hard", "learned"),
                      ("dagger@verify", "seen", "learned"), ("dagger@centroid", "search", "learned"),
                      ("dagger@centroid", "seen", "similarity")])
    full = _episodes([("iql@full", "unseen", "learned")])
    head = _episodes([("iql@head", "hard", "learned")])
    merged = merged_episodes(main, [full, head], "learned")
    assert merged.column("policy").to_pylist() == ["bc@plain", "dagger@centroid", "iql@full", "iql@head",
                                                   "dagger@verify", "dagger@centroid", "dagger@centroid"]
    assert merged.column("regime").to_pylist()[-2:] == ["search", "seen"]
    assert merged.column("perception").to_pylist()[-1] == "similarity"
    # Without IQL (left out) the table is eval_flights' own; empty parts leave no trace.
    assert merged_episodes(main, [], "learned").equals(main)
    assert merged_episodes(main.slice(0, 0), [full], "learned").column("policy").to_pylist() == ["iql@full"]


def test_a_parquet_round_trip_merges_to_the_bytes_written_at_once(tmp_path):
    rows = {"policy": ["bc@plain", "iql@full"], "regime": ["seen", "unseen"], "perception": ["learned"] * 2,
            "traj_pos_m": pa.array([[1.0, 2.0], [3.0]], pa.list_(pa.float32()))}
    whole = pa.table(rows)
    pq.write_table(whole, tmp_path / "whole.parquet", compression="zstd")
    pq.write_table(whole.slice(0, 1), tmp_path / "main.parquet")
    pq.write_table(whole.slice(1), tmp_path / "iql.parquet")
    main, iql = pq.read_table(tmp_path / "main.parquet"), pq.read_table(tmp_path / "iql.parquet")
    assert main.schema.field("traj_pos_m").type.value_field.name == "element"  # what the round trip does
    merged = merged_episodes(main, [iql], "learned")
    pq.write_table(merged, tmp_path / "merged.parquet", compression="zstd")
    assert (tmp_path / "merged.parquet").read_bytes() == (tmp_path / "whole.parquet").read_bytes()
