"""evaluate: one episodes table from the evaluation's flights (a stage per policy, the
verification regimes and the oracle re-flight) and dagger@centroid's MCAP log, every flight
judged under each of `evaluate.protocol` (`singer.learn.protocols`).

A stage of its own, apart from the flights, so that an ablation re-flies only the policies it
changed and the other policies' flights stay cached, and so that a protocol added or changed
recomputes this table and what reads it, never a flight; the merged table keeps the name,
columns and row order that studies, the report and exports read, with `<column>@<protocol>`
columns after the flights' own and the protocols' definitions in its schema metadata.
"""

from __future__ import annotations

from singer.report.tables import IQL_POLICIES, TABLE1_POLICIES, VERIFY_POLICY
from stages.common import ROW_GROUP

# The parts in the order the paper's tables read them: the Table-1 policies in their paper
# regimes, IQL's, then what goes beyond the paper (the verify variant, the verification regimes)
# and the oracle re-flight.
PARTS = (*(f"eval_{n}" for n in TABLE1_POLICIES), *(f"eval_{n}" for n in IQL_POLICIES), f"eval_{VERIFY_POLICY}",
         "eval_verify", "eval_oracle")
LOGGED = "eval_dagger@centroid"  # the stage whose MCAP log holds the kept flights


def merged_episodes(parts: list):
    """One episodes table from the parts, in order. Empty parts leave no trace; list columns
    keep Arrow's own child name ("item"), which a Parquet round trip renames, so the table is
    the bytes that one stage flying every policy wrote."""
    import pyarrow as pa

    kept = [p for p in parts if p.num_rows] or parts[:1]
    schema = pa.schema([pa.field(f.name, pa.list_(f.type.value_type), f.nullable, f.metadata)
                        if pa.types.is_list(f.type) else f for f in kept[0].schema])
    return pa.concat_tables([p.cast(schema) for p in kept]).combine_chunks()


def run(ctx):
    import shutil

    import pyarrow.parquet as pq

    from singer.io.foxglove import FlightLog
    from singer.learn.protocols import judged_table, resolve

    protocols = resolve(ctx.cfg.evaluate.protocol)
    parts = [pq.read_table(ctx.input(f"{stage}.episodes")) for stage in PARTS if ctx.has_input(f"{stage}.episodes")]
    table = judged_table(merged_episodes(parts), protocols)
    pq.write_table(table, ctx.output("episodes"), compression="zstd", row_group_size=ROW_GROUP)
    if ctx.has_input(f"{LOGGED}.mcap"):
        shutil.copyfile(ctx.input(f"{LOGGED}.mcap"), ctx.output("mcap"))
    else:  # dagger@centroid left out of the run: a log without flights
        with FlightLog(ctx.output("mcap")):
            pass
    ctx.summary.update(episodes=table.num_rows, policies=list(dict.fromkeys(table.column("policy").to_pylist())),
                       successes={p.name: sum(table.column(f"success@{p.name}").to_pylist()) for p in protocols},
                       inexact={p.name: table.num_rows - sum(table.column(f"exact@{p.name}").to_pylist())
                                for p in protocols})
