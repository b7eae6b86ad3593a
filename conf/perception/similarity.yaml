defaults:
  - learned
  - _self_
backend: similarity
eval_backend: similarity
