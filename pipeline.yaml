# The default singer pipeline. A stage's key covers the Python files its `run` module imports
# (traced by the engine), the config subtrees in `params:`, the contents of the files named by
# `files:` and its inputs' hashes, so the cache cannot go stale. Every key: docs/pipeline.md.
schema: singer.schema:Config   # the composed config is checked against it before any stage runs
stages:
  scene:
    run: stages.scene:run
    params: [scene, collision]
    files: [scene.path, scene.yaml]   # a user's PLY and its metadata, hashed by content
    outs: {ply: scene.ply, meta: scene.yaml, field: collision.npz}

  expert:
    run: stages.expert:run
    params: [expert, sim, camera]
    deps: [scene.ply, scene.meta, scene.field]
    outs: {trajectories: trajectories.parquet, launches: launches.parquet, mcap: expert.mcap}

  augment:
    run: stages.augment:run
    params: [augment, expert.mpc, sim, camera]
    deps: [scene.ply, scene.meta, scene.field, expert.trajectories]
    outs: {samples: samples.parquet}

  perception_train:
    run: stages.perception_train:run
    params: [perception, camera, torch_threads]
    deps: [scene.ply, scene.meta, scene.field]
    outs: {weights: segmenter.safetensors, config: segmenter.json, metrics: metrics.json,
           embeddings: text_embeddings.npz}

  heatmaps:
    run: stages.heatmaps:run
    params: [perception, camera]
    files: [perception.clipseg.path]  # CLIPSeg weights folder, when perception=clipseg
    deps: [scene.ply, scene.meta, scene.field, augment.samples, perception_train.weights, perception_train.config, perception_train.embeddings]
    outs: {heatmaps: heatmaps.parquet}

  search:
    run: stages.search:run
    params: [verify.search, verify.demos_per_object, verify.absent_demos_per_query, verify.absent_demo_turns, expert,
             sim, camera, perception]
    files: [perception.clipseg.path]  # CLIPSeg weights folder, when perception=clipseg
    deps: [scene.ply, scene.meta, scene.field, expert.trajectories,
           perception_train.weights, perception_train.config, perception_train.embeddings]
    outs: {samples: samples.parquet, heatmaps: heatmaps.parquet, searches: searches.parquet}

  bc:
    foreach:
      plain: {policy.centroid: false}
      centroid: {policy.centroid: true}
      verify:                 # beyond the paper: centroid + arrival output + the search demonstrations
        set: {policy.centroid: true, policy.arrival: true}
        deps: [search.samples, search.heatmaps]
        params: [verify.arrival_weight]
    run: stages.bc:run
    params: [bc, policy, camera, torch_threads]
    deps: [augment.samples, heatmaps.heatmaps]
    outs: {weights: policy.safetensors, config: policy.json, curves: curves.parquet}

  dagger:
    foreach:
      plain: {policy.centroid: false}
      centroid: {policy.centroid: true}
      verify:                 # beyond the paper: + search rollouts, search-convention labels, declared arrival
        set: {policy.centroid: true, policy.arrival: true}
        deps: [search.samples, search.heatmaps, search.searches]
        params: [verify.search, verify.threshold, verify.consecutive, verify.search_rollouts_per_round,
                 verify.arrival_weight]
    run: stages.dagger:run
    params: [dagger, policy, camera, sim, rollout, augment, expert.mpc, perception, torch_threads]
    files: [perception.clipseg.path]  # CLIPSeg weights folder, when perception=clipseg
    deps: [bc@${variant}.weights, bc@${variant}.config, scene.ply, scene.meta, scene.field,
           expert.trajectories, augment.samples, heatmaps.heatmaps,
           perception_train.weights, perception_train.config, perception_train.embeddings]
    outs: {weights: policy.safetensors, config: policy.json, rounds: rounds.parquet}

  failures:
    run: stages.failures:run
    params: [failures, sim, rollout, camera, augment, expert.mpc, perception]
    files: [perception.clipseg.path]  # CLIPSeg weights folder, when perception=clipseg
    deps: [dagger@centroid.weights, dagger@centroid.config, scene.ply, scene.meta, scene.field,
           expert.trajectories, perception_train.weights, perception_train.config, perception_train.embeddings]
    outs: {offline: offline.parquet, hard: hard_branches.json}

  iql:
    foreach:  # each variant keys on its own step budget only: a change to one leaves the other cached
      full: {set: {iql.mode: full}, params: [iql.steps_full]}
      head: {set: {iql.mode: head}, params: [iql.steps_head]}
    run: stages.iql:run
    params: [iql.mode, iql.expectile, iql.temperature, iql.gamma, iql.tau, iql.batch_size, iql.lr, torch_threads]
    deps: [failures.offline, dagger@centroid.weights, dagger@centroid.config]
    outs: {weights: policy.safetensors, config: policy.json, losses: losses.parquet}

  # The evaluation, a stage per policy: an ablation re-flies only the policies it changed, and the
  # BC policies' flights need not wait for DAgger and the failure stage. Listed after failures and
  # iql, so that with engine.jobs = 2 those start first when both are ready (the order breaks ties).
  eval_bc:
    foreach: [plain, centroid]
    run: stages.eval_flights:fly_policy
    params: [evaluate.queries, evaluate.seen_per_object, evaluate.unseen_per_object, evaluate.seen_branches, sim,
             rollout, camera, perception, expert.mpc, augment]
    files: [perception.clipseg.path]  # CLIPSeg weights folder, when perception=clipseg
    deps: [bc@${variant}.weights, bc@${variant}.config, scene.ply, scene.meta, scene.field, expert.trajectories,
           expert.launches, perception_train.weights, perception_train.config, perception_train.embeddings]
    outs: {episodes: episodes.parquet}

  eval_dagger:
    foreach:
      plain: {}
      # + the hard regimes from the failure stage's branches (optional: `engine.skip` may leave it
      # out), and the first flights' frames in the MCAP log
      centroid:
        params: [evaluate.hard_heldout_per_branch, evaluate.mcap_episodes]
        optional_deps: [failures.hard]
        outs: {mcap: eval.mcap}
      verify: {params: [verify.threshold, verify.consecutive]}  # declared arrival ends a flight
    run: stages.eval_flights:fly_policy
    params: [evaluate.queries, evaluate.seen_per_object, evaluate.unseen_per_object, evaluate.seen_branches, sim,
             rollout, camera, perception, expert.mpc, augment]
    files: [perception.clipseg.path]
    deps: [dagger@${variant}.weights, dagger@${variant}.config, scene.ply, scene.meta, scene.field,
           expert.trajectories, expert.launches, perception_train.weights, perception_train.config,
           perception_train.embeddings]
    outs: {episodes: episodes.parquet}

  eval_verify:  # beyond the paper: dagger@centroid and dagger@verify on the verification regimes' starts
    run: stages.eval_flights:fly_verification
    params: [evaluate.queries, evaluate.unseen_per_object, sim, rollout, camera, perception, expert.mpc, augment,
             expert.altitude_band_m, expert.clearance_m, verify.threshold, verify.consecutive,
             verify.search_per_object, verify.distractor_per_object, verify.absent_per_query]
    files: [perception.clipseg.path]
    deps: [dagger@centroid.weights, dagger@centroid.config, dagger@verify.weights, dagger@verify.config,
           scene.ply, scene.meta, scene.field, expert.trajectories, expert.launches, perception_train.weights,
           perception_train.config, perception_train.embeddings]
    outs: {episodes: episodes.parquet}

  eval_iql:  # each IQL policy's flights: an IQL ablation recomputes only the flights of what it changed
    foreach: [full, head]
    run: stages.eval_flights:fly_iql
    params: [evaluate.queries, evaluate.unseen_per_object, evaluate.hard_heldout_per_branch, sim, rollout, camera,
             perception, expert.mpc, augment]
    files: [perception.clipseg.path]
    deps: [iql@${variant}.weights, iql@${variant}.config, scene.ply, scene.meta, scene.field, expert.trajectories,
           expert.launches, perception_train.weights, perception_train.config, perception_train.embeddings]
    optional_deps: [failures.hard]
    outs: {episodes: episodes.parquet}

  eval_oracle:  # the best Table-1 policy (by seen success) again, on the oracle heatmaps
    run: stages.eval_flights:fly_oracle
    params: [evaluate.queries, evaluate.seen_per_object, evaluate.unseen_per_object, evaluate.seen_branches,
             evaluate.oracle_backend, sim, rollout, camera, perception, expert.mpc, augment]
    files: [perception.clipseg.path]
    deps: [scene.ply, scene.meta, scene.field, expert.trajectories, expert.launches, perception_train.weights,
           perception_train.config, perception_train.embeddings]
    # Each Table-1 policy the run has: its flights (for the seen success) and its weights.
    optional_deps: [eval_bc@*.episodes, eval_dagger@plain.episodes, eval_dagger@centroid.episodes,
                    bc@plain.weights, bc@plain.config, bc@centroid.weights, bc@centroid.config,
                    dagger@plain.weights, dagger@plain.config, dagger@centroid.weights, dagger@centroid.config]
    outs: {episodes: episodes.parquet}

  evaluate:  # one episodes table (and the MCAP log) from the evaluation's stages, judged under each protocol
    run: stages.evaluate:run
    params: [evaluate.protocol]  # read here only: a protocol added or changed re-flies nothing
    deps: [eval_oracle.episodes]
    optional_deps: [eval_bc@*.episodes, eval_dagger@*.episodes, eval_dagger@centroid.mcap, eval_iql@*.episodes,
                    eval_verify.episodes]
    outs: {episodes: episodes.parquet, mcap: eval.mcap}

  report:
    run: stages.report:run
    publish: reports/latest     # the engine copies the outputs here after every run, cached or not
    params: [report, camera, perception.eval_backend, verify.search.yaw_rate_rps, expert.nbranches, iql.steps_full,
             iql.steps_head]
    deps: [evaluate.episodes, scene.ply, scene.meta, scene.field, heatmaps.heatmaps, augment.samples,
           perception_train.metrics]
    optional_deps: [dagger@plain.rounds, dagger@centroid.rounds, bc@plain.curves, bc@centroid.curves,
                    dagger@centroid.weights, iql@full.weights, iql@head.weights]
    outs: {report: report.md, outcomes: outcomes.png, dagger_curve: dagger_curve.png,
           trajectories: trajectories.png, heatmaps: heatmaps.png, failures: failures.png,
           bc_loss: bc_loss.png, search_tracks: search_tracks.png}
