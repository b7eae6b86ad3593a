# Declared arrival against the paper's best policy over two seeds (`singer study verify`). The default
# profile leaves the verify variant out (its 15-minute budget), so each member puts it back
# (`engine.skip=[]`); seed 0 reuses `make run`'s stages when the store is shared and adds only the
# verify variant and a new evaluation.
desc: "Beyond the paper: declared arrival (dagger@verify) against dagger@centroid on the paper's regimes and on search, distractor and absent starts, two seeds."
members:
  seed0: [seed=0, "engine.skip=[]"]
  seed1: [seed=1, "engine.skip=[]"]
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
