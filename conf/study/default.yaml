# The default study (`make study`): the default pipeline (profile small) at seeds 0, 1 and 2, in one store.
# Each member is one `singer run` with its overrides, cached per stage: adding a member runs only that member.
# Write your own ablation as another file here, e.g. members {plain: [policy.centroid=false], ...}.
members:
  seed0: [seed=0]
  seed1: [seed=1]
  seed2: [seed=2]
inputs: [evaluate.episodes]
aggregate: singer.report.study:aggregate
publish: reports/study/${name}
params:
  perception: learned          # the heatmaps the compared flights used (evaluate's eval_backend)
  bootstrap_resamples: 2000
  bootstrap_seed: 0
  comparisons:                 # [A, B, regime]: an exact McNemar test on the starts both flew
    - [bc@centroid, bc@plain, seen]
    - [dagger@centroid, dagger@plain, seen]
    - [dagger@plain, bc@plain, seen]
    - [dagger@centroid, bc@centroid, seen]
    - [dagger@centroid, bc@centroid, unseen]
    - [iql@full, dagger@centroid, hard]            # the selection starts: biased toward anything but DAgger
    - [iql@head, dagger@centroid, hard]
    - [iql@full, dagger@centroid, hard_heldout]    # fresh starts of the same branches: the fair comparison
    - [iql@head, dagger@centroid, hard_heldout]
    # The verify variant (declared arrival) is left out of the default run: `singer study verify`.
