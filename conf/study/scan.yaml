# The pipeline on a capture as its tool exported it (`singer study scan`): tests/data/scan, a 3DGS export
# brought in by its YAML (docs/own-scene.md), at the small profile, seed 0; the paper's comparisons on it.
desc: "The small profile on a 3DGS export brought in by its YAML (tests/data/scan, docs/own-scene.md), seed 0: the paper's comparisons in a scene that is not the embedded room."
members:
  scan_s0: [seed=0, scene=ply, scene.path=tests/data/scan/donut.ply]
inputs: [evaluate.episodes]
aggregate: singer.report.study:aggregate
publish: reports/study/${name}
params:
  perception: learned          # the heatmaps the compared flights used (evaluate's eval_backend)
  protocols: [paper_text, reference]   # every flight judged under each (evaluate.protocol; docs/evaluation.md)
  bootstrap_resamples: 2000
  bootstrap_seed: 0
  comparisons:                 # [A, B, regime]: an exact McNemar test on the starts both flew
    - [bc@centroid, bc@plain, seen]
    - [dagger@centroid, dagger@plain, seen]
    - [dagger@plain, bc@plain, seen]
    - [dagger@centroid, bc@centroid, seen]
    - [dagger@centroid, bc@centroid, unseen]
    - [iql@full, dagger@centroid, hard]            # the selection starts: biased toward anything but DAgger
    - [iql@head, dagger@centroid, hard]
    - [iql@full, dagger@centroid, hard_heldout]    # fresh starts of the same branches: the fair comparison
    - [iql@head, dagger@centroid, hard_heldout]
    # The verify variant (declared arrival) is left out of the default run: `singer study verify`.
  claims:                      # the paper's claims, each judged by the comparison of the same [a, b, regime]
    - {claim: DAgger beats BC (plain), a: dagger@plain, b: bc@plain, regime: seen}
    - {claim: DAgger beats BC (centroid), a: dagger@centroid, b: bc@centroid, regime: seen}
    - {claim: centroid conditioning helps DAgger, a: dagger@centroid, b: dagger@plain, regime: seen}
    - {claim: centroid conditioning helps BC, a: bc@centroid, b: bc@plain, regime: seen}
    - {claim: IQL (full actor) recovers hard failures, a: iql@full, b: dagger@centroid, regime: hard}
    - {claim: IQL (full actor) recovers hard failures, a: iql@full, b: dagger@centroid, regime: hard_heldout}
    - {claim: IQL (output layer) recovers hard failures, a: iql@head, b: dagger@centroid, regime: hard}
    - {claim: IQL (output layer) recovers hard failures, a: iql@head, b: dagger@centroid, regime: hard_heldout}
