"""evaluate: one episodes table from the evaluation's flights (eval_flights, eval_iql@full,
eval_iql@head) and eval_flights' MCAP log.

A stage of its own, apart from the flights, so that an IQL ablation re-flies only the IQL
policies and the other policies' flights do not wait for IQL's training; the merged table
keeps the name, columns and row order that studies, the report and exports read.
"""

from __future__ import annotations

from singer.report.tables import IQL_POLICIES, TABLE1_POLICIES, VERIFY_REGIMES
from stages.common import ROW_GROUP


def merged_episodes(main, iql: list, learned: str):
    """One episodes table from eval_flights' (`main`) and the IQL stages' (`iql`, in IQL
    order), in the order the paper's tables read them: the Table-1 policies in their paper
    regimes (main's leading rows), then IQL's, then the rest of main (the verify variant,
    the verification regimes, the oracle re-flight). List columns keep Arrow's own child
    name ("item"), which a Parquet round trip renames, so the table is the bytes that one
    stage flying every policy wrote."""
    import pyarrow as pa

    policy, regime, perception = (main.column(c).to_pylist() for c in ("policy", "regime", "perception"))
    head = 0
    while (head < main.num_rows and policy[head] in TABLE1_POLICIES and regime[head] not in VERIFY_REGIMES
           and perception[head] == learned):
        head += 1
    parts = [p for p in [main.slice(0, head), *iql, main.slice(head)] if p.num_rows] or [main]
    schema = pa.schema([pa.field(f.name, pa.list_(f.type.value_type), f.nullable, f.metadata)
                        if pa.types.is_list(f.type) else f for f in parts[0].schema])
    return pa.concat_tables([p.cast(schema) for p in parts]).combine_chunks()


def run(ctx):
    import shutil

    import pyarrow.parquet as pq

    main = pq.read_table(ctx.input("eval_flights.episodes"))
    iql = [pq.read_table(ctx.input(f"eval_{n}.episodes")) for n in IQL_POLICIES if ctx.has_input(f"eval_{n}.episodes")]
    table = merged_episodes(main, iql, str(ctx.cfg.perception.eval_backend))
    pq.write_table(table, ctx.output("episodes"), compression="zstd", row_group_size=ROW_GROUP)
    shutil.copyfile(ctx.input("eval_flights.mcap"), ctx.output("mcap"))
    ctx.summary.update(episodes=table.num_rows, policies=list(dict.fromkeys(table.column("policy").to_pylist())))
