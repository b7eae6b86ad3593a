# The data-scale curve (`singer study scale`): is behavioural cloning's failure a data problem?
# bc@plain, bc@centroid and dagger@centroid trained at 12, 36 and 110 RRT* branches per target (110 is the
# paper's count), three seeds each, and flown on the same seen starts. One planner tree per target
# (rrt_iterations 16000 at every point: 8000 leaves one target 87 candidates, short of 110), so the branch sets are nested: farthest-point
# order picks the same first 12 at every point, and the seen starts come from those 12 (evaluate.seen_branches).
# The unseen launches keep 0.5 m from every training branch, so they differ between points.
# Left out: the search/verify variant, failure collection and IQL, and dagger@plain (not on the curve).
# Every member is cached, so an interrupted study resumes.
desc: "Is behavioural cloning's failure a data problem? BC and DAgger at 12, 36 and 110 RRT* branches per target, three seeds, paired on the same starts."
common: [expert.rrt_iterations=16000, evaluate.seen_branches=12, "engine.skip=[search,failures,dagger@plain]"]
members:
  b12_s0: [seed=0, expert.nbranches=12]
  b36_s0: [seed=0, expert.nbranches=36]
  b12_s1: [seed=1, expert.nbranches=12]
  b36_s1: [seed=1, expert.nbranches=36]
  b12_s2: [seed=2, expert.nbranches=12]
  b36_s2: [seed=2, expert.nbranches=36]
  b110_s0: [seed=0, expert.nbranches=110]
  b110_s1: [seed=1, expert.nbranches=110]
  b110_s2: [seed=2, expert.nbranches=110]
inputs: [evaluate.episodes]
aggregate: singer.report.scale:aggregate
publish: reports/study/${name}
params:
  x: expert.nbranches
  x_label: training branches per target (RRT*)
  stratum: seed
  regime: seen
  perception: learned
  protocols: [paper_text, reference]
  bootstrap_resamples: 2000
  bootstrap_seed: 0
  comparisons:                 # [A, B, regime] at every point
    - [bc@centroid, bc@plain, seen]
    - [dagger@centroid, bc@centroid, seen]
    - [dagger@centroid, bc@centroid, unseen]
  trend:                       # [policy, regime]: each point against 12 branches, on the same starts
    - [bc@plain, seen]
    - [bc@centroid, seen]
    - [dagger@centroid, seen]
