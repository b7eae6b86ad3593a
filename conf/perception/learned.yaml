backend: learned       # heatmaps the policy trains on: similarity | learned | clipseg
eval_backend: learned  # heatmaps at deployment (DAgger rollouts, evaluation)
clipseg:
  path: null           # a local CIDAS/clipseg-rd64-refined directory
  batch_size: 8
train:
  frames: 1200
  epochs: 12
  batch_size: 32
  lr: 2.0e-3
  val_fraction: 0.15
  precision: auto     # as bc.precision: bf16 autocast where the CPU has AVX-512 BF16 / AMX, else fp32
