# The default study (`make study`): the default pipeline (profile small) at seeds 0, 1 and 2, in one store.
# Each member is one `singer run` with its overrides, cached per stage: adding a member runs only that member.
# Write your own ablation as another file here, e.g. members {plain: [policy.centroid=false], ...}.
desc: The small profile at seeds 0, 1 and 2, one store; the paper's claims as paired tests (`make study`).
members:
  seed0: [seed=0]
  seed1: [seed=1]
  seed2: [seed=2]
inputs: [evaluate.episodes]
aggregate: singer.report.study:aggregate
publish: reports/study/${name}
params:
  perception: learned          # the heatmaps the compared flights used (evaluate's eval_backend)
  protocols: [paper_text, reference]   # every flight judged under each (evaluate.protocol; docs/evaluation.md)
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
  claims:                      # the paper's claims, each judged by the comparison of the same [a, b, regime]
    - {claim: DAgger beats BC (plain), a: dagger@plain, b: bc@plain, regime: seen}
    - {claim: DAgger beats BC (centroid), a: dagger@centroid, b: bc@centroid, regime: seen}
    - {claim: centroid conditioning helps DAgger, a: dagger@centroid, b: dagger@plain, regime: seen}
    - {claim: centroid conditioning helps BC, a: bc@centroid, b: bc@plain, regime: seen}
    - {claim: IQL (full actor) recovers hard failures, a: iql@full, b: dagger@centroid, regime: hard}
    - {claim: IQL (full actor) recovers hard failures, a: iql@full, b: dagger@centroid, regime: hard_heldout}
    - {claim: IQL (output layer) recovers hard failures, a: iql@head, b: dagger@centroid, regime: hard}
    - {claim: IQL (output layer) recovers hard failures, a: iql@head, b: dagger@centroid, regime: hard_heldout}
