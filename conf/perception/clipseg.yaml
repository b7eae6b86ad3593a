defaults:
  - learned
  - _self_
backend: clipseg
eval_backend: clipseg
clipseg:
  path: ???
