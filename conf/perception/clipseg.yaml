defaults:
  - learned
  - _self_
backend: clipseg
eval_backend: clipseg
# clipseg.path is required: perception=clipseg perception.clipseg.path=DIR (a local
# CIDAS/clipseg-rd64-refined directory). Left null here, the config check names it; Hydra's
# "???" would not work, as a missing value does not replace learned.yaml's null.
