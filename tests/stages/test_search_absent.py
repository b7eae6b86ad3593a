"""The search stage's absent-query demonstrations (off by default): hold-and-turn samples with
the absent query and arrival label 0, filed beside the search demos but not in searches.parquet;
the search demos themselves are unchanged by them."""

import shutil

import pyarrow.parquet as pq

from conftest_stages import run_project

TINY = ["profile=tiny"]


def _export(project, store, artifact, out, *overrides):
    run_project(project, store, "export", *TINY, *overrides, artifact, str(out))
    return out


def test_absent_demos_join_the_samples_not_the_searches(tiny_bc, tmp_path):
    project, bc_store = tiny_bc
    store = tmp_path / "store"
    shutil.copytree(bc_store, store, symlinks=True)
    on = ("verify.absent_demos_per_query=1", "verify.absent_demo_turns=0.25")
    run_project(project, store, "run", "search", *TINY)
    run_project(project, store, "run", "search", *TINY, *on)

    base = pq.read_table(_export(project, store, "search.samples", tmp_path / "base.parquet"),
                         columns=["branch_id", "query", "arrival"]).to_pylist()
    more = pq.read_table(_export(project, store, "search.samples", tmp_path / "more.parquet", *on),
                         columns=["branch_id", "query", "arrival"]).to_pylist()
    absent = [r for r in more if r["branch_id"] % 10_000 >= 9_000]
    assert {r["query"] for r in absent} == {"red chair", "blue bicycle"}  # the room's absent queries
    assert absent and not any(r["arrival"] for r in absent)
    # 0.25 turns at the default 0.6 rad/s: ceil(0.25 * 2 pi / 0.6 * 20) = 53 steps each (hovering clear of
    # obstacles, neither collides).
    assert len(absent) == 2 * 53
    assert [r for r in more if r["branch_id"] % 10_000 < 9_000] == base  # the search demos are unchanged
    heat = pq.read_table(_export(project, store, "search.heatmaps", tmp_path / "heat.parquet", *on),
                         columns=["sample_id"])
    assert heat.num_rows == len(more)
    searches = pq.read_table(_export(project, store, "search.searches", tmp_path / "s.parquet", *on)).to_pylist()
    assert all(r["branch_id"] % 10_000 < 9_000 for r in searches)

