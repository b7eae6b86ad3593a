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
