# A toy study: the toy pipeline at two seeds, one aggregate over their comparison tables.
members:
  s1: [seed=1]
  s2: [seed=2]
inputs: [compare.table, make_numbers.table]
aggregate: stages.toy_study:aggregate
params: {title: toy seeds}
publish: reports/study/${name}
