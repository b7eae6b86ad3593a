# DAgger's round budget (`singer study dagger_rounds`): does the small profile end DAgger too early?
# The small profile runs 5 rounds of 16 rollouts (the paper 12 of 30). In the default study of 2026-12-21
# (README at 1771b30, AMD EPYC Zen 2) every seed's centroid validation curve ends at its highest point.
# Here each seed runs 5 and 8 rounds; everything before DAgger is shared (cached), and both points fly the
# same seen starts and unseen launches, so each policy at 8 rounds is paired with itself at 5. The 5-round
# members are the default study's (`make study`), cached. Cost on 2 cores: 26 min 29 s for the three 8-round
# members (2026-12-21, AMD EPYC Zen 2; dagger, failures, IQL and the DAgger/IQL flights rerun).
desc: "Does the small profile end DAgger too early? 5 against 8 DAgger rounds per seed, paired on the same starts."
members:
  r5_s0: [seed=0, dagger.rounds=5]
  r5_s1: [seed=1, dagger.rounds=5]
  r5_s2: [seed=2, dagger.rounds=5]
  r8_s0: [seed=0, dagger.rounds=8]
  r8_s1: [seed=1, dagger.rounds=8]
  r8_s2: [seed=2, dagger.rounds=8]
inputs: [evaluate.episodes]
aggregate: singer.report.scale:aggregate
publish: reports/study/${name}
params:
  x: dagger.rounds
  x_label: DAgger rounds (16 rollouts each)
  stratum: seed
  regime: seen
  perception: learned
  bootstrap_resamples: 2000
  bootstrap_seed: 0
  comparisons:                 # [A, B, regime] at every point
    - [dagger@centroid, dagger@plain, seen]
    - [dagger@centroid, bc@centroid, seen]
  trend:                       # [policy, regime]: 8 rounds against 5, on the same starts
    - [dagger@centroid, seen]
    - [dagger@centroid, unseen]
    - [dagger@plain, seen]
