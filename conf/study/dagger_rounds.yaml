# DAgger's round budget (`singer study dagger_rounds`): does the small profile stop DAgger too early?
# The small profile runs 5 rounds of 16 rollouts (the paper 12 of 30); at this stop's code every seed's
# validation curve peaks at its last round. Here each seed runs 5 and 8 rounds; everything before DAgger
# is shared (cached), and both points fly the same seen starts and unseen launches, so each policy at 8
# rounds is paired with itself at 5. The 5-round members are the default study's (`make study`), cached.
# Cost on 2 cores: about 8 min per 8-round member (dagger, failures, IQL and the DAgger/IQL flights rerun).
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
