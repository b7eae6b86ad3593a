# The default singer pipeline. Each stage declares the code and config it reads, so the
# cache can never go stale; see DESIGN.md for the meaning of every key.
schema: singer.schema:Config   # the composed config is checked against it before any stage runs
stages:
  scene:
    run: stages.scene:run
    code: [stages/scene.py, stages/common.py, singer/sim]
    params: [scene, collision]
    outs: {ply: scene.ply, meta: scene.yaml, field: collision.npz}

  expert:
    run: stages.expert:run
    code: [stages/expert.py, stages/common.py, singer/sim, singer/expert, singer/io]
    params: [expert, sim, camera]
    deps: [scene.ply, scene.meta, scene.field]
    outs: {trajectories: trajectories.parquet, launches: launches.parquet, mcap: expert.mcap}

  augment:
    run: stages.augment:run
    code: [stages/augment.py, stages/common.py, singer/sim, singer/expert, singer/policy/history.py]
    params: [augment, expert.mpc, sim, camera]
    deps: [scene.ply, scene.meta, scene.field, expert.trajectories]
    outs: {samples: samples.parquet}

  perception_train:
    run: stages.perception_train:run
    code: [stages/perception_train.py, stages/common.py, singer/sim, singer/perception]
    params: [perception, camera]
    deps: [scene.ply, scene.meta, scene.field]
    outs: {weights: segmenter.safetensors, config: segmenter.json, metrics: metrics.json,
           embeddings: text_embeddings.npz}

  heatmaps:
    run: stages.heatmaps:run
    code: [stages/heatmaps.py, stages/common.py, singer/sim, singer/perception]
    params: [perception, camera]
    deps: [scene.ply, scene.meta, scene.field, augment.samples, perception_train.weights, perception_train.config, perception_train.embeddings]
    outs: {heatmaps: heatmaps.parquet}

  bc:
    foreach:
      plain: {policy.centroid: false}
      centroid: {policy.centroid: true}
    run: stages.bc:run
    code: [stages/bc.py, stages/common.py, singer/policy, singer/learn]
    params: [bc, policy, camera]
    deps: [augment.samples, heatmaps.heatmaps]
    outs: {weights: policy.safetensors, config: policy.json, curves: curves.parquet}

  dagger:
    foreach:
      plain: {policy.centroid: false}
      centroid: {policy.centroid: true}
    run: stages.dagger:run
    code: [stages/dagger.py, stages/common.py, singer/sim, singer/expert, singer/perception, singer/policy, singer/learn]
    params: [dagger, policy, camera, sim, augment, expert.mpc, perception]
    deps: [bc@${variant}.weights, bc@${variant}.config, scene.ply, scene.meta, scene.field,
           expert.trajectories, augment.samples, heatmaps.heatmaps,
           perception_train.weights, perception_train.config, perception_train.embeddings]
    outs: {weights: policy.safetensors, config: policy.json, rounds: rounds.parquet}

  failures:
    run: stages.failures:run
    code: [stages/failures.py, stages/common.py, singer/sim, singer/expert, singer/perception, singer/policy, singer/learn]
    params: [failures, sim, camera, augment, expert.mpc, perception]
    deps: [dagger@centroid.weights, dagger@centroid.config, scene.ply, scene.meta, scene.field,
           expert.trajectories, perception_train.weights, perception_train.config, perception_train.embeddings]
    outs: {offline: offline.parquet, hard: hard_branches.json}

  iql:
    foreach:
      full: {iql.mode: full}
      head: {iql.mode: head}
    run: stages.iql:run
    code: [stages/iql.py, stages/common.py, singer/policy, singer/learn]
    params: [iql]
    deps: [failures.offline, dagger@centroid.weights, dagger@centroid.config]
    outs: {weights: policy.safetensors, config: policy.json, losses: losses.parquet}

  evaluate:
    run: stages.evaluate:run
    code: [stages/evaluate.py, stages/common.py, singer/sim, singer/expert, singer/perception, singer/policy, singer/learn, singer/io]
    params: [evaluate, sim, camera, perception, expert.mpc, augment]
    deps: [scene.ply, scene.meta, scene.field, expert.trajectories, expert.launches,
           failures.hard, perception_train.weights, perception_train.config, perception_train.embeddings,
           bc@plain.weights, bc@plain.config, bc@centroid.weights, bc@centroid.config,
           dagger@plain.weights, dagger@plain.config, dagger@centroid.weights, dagger@centroid.config,
           iql@full.weights, iql@full.config, iql@head.weights, iql@head.config]
    outs: {episodes: episodes.parquet, mcap: eval.mcap}

  report:
    run: stages.report:run
    publish: reports/latest     # the engine copies the outputs here after every run, cached or not
    code: [stages/report.py, stages/common.py, singer/report]
    params: [report, camera]
    deps: [evaluate.episodes, dagger@plain.rounds, dagger@centroid.rounds,
           bc@plain.curves, bc@centroid.curves, scene.ply, scene.meta, scene.field,
           heatmaps.heatmaps, augment.samples, perception_train.metrics,
           dagger@centroid.weights, iql@full.weights, iql@head.weights]
    outs: {report: report.md, outcomes: outcomes.png, dagger_curve: dagger_curve.png,
           trajectories: trajectories.png, heatmaps: heatmaps.png, failures: failures.png,
           bc_loss: bc_loss.png}
