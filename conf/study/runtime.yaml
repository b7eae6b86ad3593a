# ONNX Runtime in the loop (`singer study runtime`): the same pipeline with every flight's networks
# (SV-Net and the learned segmenter) on torch eager or on ONNX Runtime (`rollout.runtime`), paired on the
# same starts. The BC policies do not fly while they train, so their arms fly the same weights: a pure
# runtime comparison. DAgger, failure collection and IQL fly while they train, so theirs compare the
# whole chain. The stage wall times per member are in the report's provenance header.
desc: "ONNX Runtime in the loop: every flight's networks on torch eager or on ONNX Runtime, the same pipeline, paired on the same starts, with each member's stage wall times."
members:
  torch_s0: [seed=0]
  onnx_s0: [seed=0, rollout.runtime=onnx]
inputs: [evaluate.episodes]
aggregate: singer.report.scale:aggregate
publish: reports/study/${name}
params:
  arms:
    torch: []
    onnx: [rollout.runtime=onnx]
  x_label: runtime
  stratum: seed
  regime: seen
  perception: learned
  protocols: [paper_text, reference]
  bootstrap_resamples: 2000
  bootstrap_seed: 0
  comparisons:                 # [A, B, regime] within each arm
    - [dagger@centroid, bc@centroid, seen]
  trend:                       # [policy, regime]: onnx against torch, on the same starts
    - [bc@plain, seen]
    - [bc@centroid, seen]
    - [bc@centroid, unseen]
    - [dagger@plain, seen]
    - [dagger@centroid, seen]
    - [dagger@centroid, unseen]
    - [iql@full, hard_heldout]
