# Declared arrival against the paper's best policy over two seeds (`singer study verify`): seed 0 is
# `make run`'s (cached when the store is shared), so this costs one more run, about 27 min on 2 cores.
members:
  seed0: [seed=0]
  seed1: [seed=1]
inputs: [evaluate.episodes]
aggregate: singer.report.study:aggregate
publish: reports/study/${name}
params:
  perception: learned
  bootstrap_resamples: 2000
  bootstrap_seed: 0
  comparisons:                 # [A, B, regime]: exact McNemar on the starts both flew, success judged from outside
    - [dagger@verify, dagger@centroid, seen]
    - [dagger@verify, dagger@centroid, unseen]
    - [dagger@verify, dagger@centroid, search]
    - [dagger@verify, dagger@centroid, distractor]
    - [dagger@centroid, bc@centroid, seen]
