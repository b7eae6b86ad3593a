# Does IQL's budget explain the gap to the paper (`singer study iql_budget`)? The small profile trains
# 3,000 (full actor) / 1,000 (output layer) IQL steps; the paper 100K / 10K. Both budgets, three seeds, on the
# same offline data, DAgger policy and hard branches (failure collection depends on dagger@centroid only), so
# the held-out hard starts and the unseen launches are the same starts at both budgets: paired tests across
# budgets. Left out: the verify variant and the pre-centroid variants (not part of the question).
# Cost on 2 cores: about 20 min of IQL per paper-budget member (100K steps of three 256-256 MLPs and the
# head at batch 256). Only the IQL policies' flights (eval_iql@full / @head, under a minute) differ between
# the two budgets of a seed: the other policies' flights (eval_bc@*, eval_dagger@*, eval_oracle: about 5 min) are shared.
desc: "Does IQL's step budget explain the gap to the paper? The small profile's 3K / 1K IQL steps against the paper's 100K / 10K, three seeds, paired."
common: ["engine.skip=[search,bc@plain]"]
members:
  small_s0: [seed=0, iql.steps_full=3000, iql.steps_head=1000]
  paper_s0: [seed=0, iql.steps_full=100000, iql.steps_head=10000]
  small_s1: [seed=1, iql.steps_full=3000, iql.steps_head=1000]
  paper_s1: [seed=1, iql.steps_full=100000, iql.steps_head=10000]
  small_s2: [seed=2, iql.steps_full=3000, iql.steps_head=1000]
  paper_s2: [seed=2, iql.steps_full=100000, iql.steps_head=10000]
inputs: [evaluate.episodes]
aggregate: singer.report.scale:aggregate
publish: reports/study/${name}
params:
  x: iql.steps_full
  x_label: IQL steps, full actor (the output-layer variant trains a tenth / a third of it)
  stratum: seed
  regime: hard_heldout
  perception: learned
  bootstrap_resamples: 2000
  bootstrap_seed: 0
  comparisons:                 # [A, B, regime] at each budget
    - [iql@full, dagger@centroid, hard_heldout]
    - [iql@head, dagger@centroid, hard_heldout]
    - [iql@full, dagger@centroid, unseen]
    - [iql@head, dagger@centroid, unseen]
  trend:                       # the paper's budget against the small one, on the same starts
    - [iql@full, hard_heldout]
    - [iql@head, hard_heldout]
    - [iql@full, unseen]
    - [iql@head, unseen]
