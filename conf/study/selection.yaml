# The selection effects between the paper as written and the paper as run (`singer study selection`):
# each switch of the code that made the paper's numbers, one at a time against singer's own choice, on
# the same starts, judged under both protocols. Arms (params.arms: the overrides that make each arm;
# every member is an arm plus a seed, and every arm is tested against `ours`):
# - rollback_on_test: DAgger's best round chosen on the evaluation's own first seen starts (12 of its
#   150; the reference drew 40 of 50 per object) instead of starts no evaluation flies;
# - exact_starts: the seen flights start at each branch's own first state instead of a perturbed one;
# - reference_dagger: the reference's DAgger schedule: 12 rounds of 8 rollouts per object, beta 0.8
#   decaying x0.92 per round, the deviation filter on the labels, lr 2e-5, patience 5 (dagger@plain
#   left out: the question is the final policy's);
# - reference_throughout: the reference protocol in DAgger's validation and the failure collection too,
#   so "the paper as run" is trained, not only judged, that way.
# The IQL selection (hard against hard_heldout) needs no switch: both regimes are flown in every member.
desc: "Selection effects: each of the reference code's choices (rollback on test starts, exact seen starts, its DAgger schedule, its protocol in training) against singer's, paired on the same starts under both protocols."
members:
  ours_s0: [seed=0]
  rollback_on_test_s0: [seed=0, dagger.validation=test_subset]
  exact_starts_s0: [seed=0, evaluate.seen_start=exact]
  reference_dagger_s0: [seed=0, "engine.skip=[search,dagger@plain]", dagger.beta_schedule=exponential, dagger.beta=0.8,
    dagger.beta_decay=0.92, dagger.annotate=deviation, dagger.lr=2.0e-5, dagger.rounds=12, dagger.rollouts_per_round=24,
    dagger.patience=5]
  reference_throughout_s0: [seed=0, dagger.protocol=reference, failures.protocol=reference]
  ours_s1: [seed=1]
  rollback_on_test_s1: [seed=1, dagger.validation=test_subset]
  exact_starts_s1: [seed=1, evaluate.seen_start=exact]
  reference_dagger_s1: [seed=1, "engine.skip=[search,dagger@plain]", dagger.beta_schedule=exponential, dagger.beta=0.8,
    dagger.beta_decay=0.92, dagger.annotate=deviation, dagger.lr=2.0e-5, dagger.rounds=12, dagger.rollouts_per_round=24,
    dagger.patience=5]
  reference_throughout_s1: [seed=1, dagger.protocol=reference, failures.protocol=reference]
inputs: [evaluate.episodes]
aggregate: singer.report.scale:aggregate
publish: reports/study/${name}
params:
  arms:
    ours: []
    rollback_on_test: [dagger.validation=test_subset]
    exact_starts: [evaluate.seen_start=exact]
    reference_dagger: ["engine.skip=[search,dagger@plain]", dagger.beta_schedule=exponential, dagger.beta=0.8,
      dagger.beta_decay=0.92, dagger.annotate=deviation, dagger.lr=2.0e-5, dagger.rounds=12,
      dagger.rollouts_per_round=24, dagger.patience=5]
    reference_throughout: [dagger.protocol=reference, failures.protocol=reference]
  x_label: arm
  stratum: seed
  regime: seen
  perception: learned
  protocols: [paper_text, reference]
  bootstrap_resamples: 2000
  bootstrap_seed: 0
  comparisons:                 # [A, B, regime] within each arm
    - [dagger@centroid, bc@centroid, seen]
    - [iql@full, dagger@centroid, hard]
    - [iql@full, dagger@centroid, hard_heldout]
  trend:                       # [policy, regime]: each arm against `ours`, on the same starts
    - [dagger@centroid, seen]
    - [dagger@centroid, unseen]
    - [bc@centroid, seen]
    - [dagger@plain, seen]
    - [iql@full, hard_heldout]
