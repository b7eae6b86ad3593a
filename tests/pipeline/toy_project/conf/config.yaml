defaults:
  - _self_
  - executor: local
  - profile: null

seed: 7
numbers:
  count: 20
  note: plain        # read but not used in the output: for the early-cutoff test
square:
  power: 2
  fail: none         # none | error | bad_input: for the failure tests
model:
  width: 4
  depth: 2
evaluate:
  threshold: 0.5
rounds:
  count: 3
  sleep_s: 0.0
