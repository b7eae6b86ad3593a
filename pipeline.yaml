# The default singer pipeline. A stage's key covers the Python files its `run` module imports
# (traced by the engine), the config subtrees in `params:`, the contents of the files named by
# `files:` and its inputs' hashes, so the cache cannot go stale. Every key: docs/pipeline.md.
schema: singer.schema:Config   # the composed config is checked against it before any stage runs
resolve:  # what `auto` means on this machine, fixed before keys are built: a shared cache never mixes bf16 and fp32
  bc.precision: singer.machine:precision
  dagger.precision: singer.machine:precision
  perception.train.precision: singer.machine:precision
groups:  # lists named once: `$name` in a stage's list of that kind stands for the whole list
  deps:
    scene: [scene.ply, scene.meta, scene.field]
    segmenter: [perception_train.weights, perception_train.config, perception_train.embeddings]
    flight_inputs: [$scene, expert.trajectories, expert.launches, $segmenter]  # what each evaluation flies on
  params:
    flight: [sim, rollout, camera, perception, expert.mpc, augment]  # a closed-loop flight
    table1: [evaluate.queries, evaluate.seen_per_object, evaluate.unseen_per_object, evaluate.seen_branches,
      evaluate.seen_start, $flight]
  files:
    clipseg: [perception.clipseg.path]  # CLIPSeg weights folder, when perception=clipseg
stages:
  scene: {run: stages.scene:run, outs: {ply: scene.ply, meta: scene.yaml, field: collision.npz},
    params: [scene, collision], files: [scene.path, scene.yaml, "scene.labels?"]}  # a user's PLY, its metadata and labels, hashed by content
  expert: {run: stages.expert:run, params: [expert, sim, camera], deps: [$scene],
    outs: {trajectories: trajectories.parquet, launches: launches.parquet, mcap: expert.mcap}}
  augment: {run: stages.augment:run, params: [augment, expert.mpc, sim, camera], deps: [$scene, expert.trajectories],
    outs: {samples: samples.parquet}}
  perception_train: {run: stages.perception_train:run, params: [perception, camera, torch_threads], deps: [$scene],
    outs: {weights: segmenter.safetensors, config: segmenter.json, metrics: metrics.json, embeddings: text_embeddings.npz}}
  heatmaps: {run: stages.heatmaps:run, params: [perception, camera], files: [$clipseg],
    deps: [$scene, augment.samples, $segmenter], outs: {heatmaps: heatmaps.parquet}}
  search: {run: stages.search:run, files: [$clipseg], deps: [$scene, expert.trajectories, $segmenter],
    params: [verify.search, verify.demos_per_object, verify.absent_demos_per_query, verify.absent_demo_turns, expert,
      sim, camera, perception], outs: {samples: samples.parquet, heatmaps: heatmaps.parquet, searches: searches.parquet}}
  bc: {run: stages.bc:run, params: [bc, policy, camera, torch_threads], deps: [augment.samples, heatmaps.heatmaps],
    outs: {weights: policy.safetensors, config: policy.json, curves: curves.parquet},
    foreach: {plain: {policy.centroid: false}, centroid: {policy.centroid: true},
      # beyond the paper: centroid + arrival output + the search demonstrations
      verify: {set: {policy.centroid: true, policy.arrival: true}, deps: [search.samples, search.heatmaps],
        params: [verify.arrival_weight]}}}
  dagger: {run: stages.dagger:run, files: [$clipseg],
    # dagger.validation = test_subset validates on the evaluation's own seen starts: hence the evaluate keys
    params: [dagger, policy, $flight, torch_threads, evaluate.seen_branches, evaluate.seen_start],
    deps: [bc@${variant}.weights, bc@${variant}.config, $scene, expert.trajectories, augment.samples, heatmaps.heatmaps,
      $segmenter], outs: {weights: policy.safetensors, config: policy.json, rounds: rounds.parquet},
    foreach: {plain: {policy.centroid: false}, centroid: {policy.centroid: true},
      # beyond the paper: + search rollouts, search-convention labels, declared arrival
      verify: {set: {policy.centroid: true, policy.arrival: true}, deps: [search.samples, search.heatmaps,
        search.searches], params: [verify.search, verify.threshold, verify.consecutive,
          verify.search_rollouts_per_round, verify.arrival_weight]}}}
  failures: {run: stages.failures:run, params: [failures, $flight], files: [$clipseg],
    deps: [dagger@centroid.weights, dagger@centroid.config, $scene, expert.trajectories, $segmenter],
    outs: {offline: offline.parquet, hard: hard_branches.json}}
  iql: {run: stages.iql:run, deps: [failures.offline, dagger@centroid.weights, dagger@centroid.config],
    params: [iql.mode, iql.expectile, iql.temperature, iql.gamma, iql.tau, iql.batch_size, iql.lr, torch_threads],
    outs: {weights: policy.safetensors, config: policy.json, losses: losses.parquet},
    # each variant keys on its own step budget only: a change to one leaves the other cached
    foreach: {full: {set: {iql.mode: full}, params: [iql.steps_full]},
      head: {set: {iql.mode: head}, params: [iql.steps_head]}}}
  # The evaluation, a stage per policy: an ablation re-flies only the policies it changed, and the
  # BC policies' flights need not wait for DAgger and the failure stage. Listed after failures and
  # iql, so that with engine.jobs = 2 those start first when both are ready (the order breaks ties).
  eval_bc: {run: stages.eval_flights:fly_policy, params: [$table1], files: [$clipseg], foreach: [plain, centroid],
    deps: [bc@${variant}.weights, bc@${variant}.config, $flight_inputs], outs: {episodes: episodes.parquet}}
  eval_dagger: {run: stages.eval_flights:fly_policy, params: [$table1], files: [$clipseg],
    deps: [dagger@${variant}.weights, dagger@${variant}.config, $flight_inputs], outs: {episodes: episodes.parquet},
    # centroid: + the hard regimes from the failure stage's branches (optional: `engine.skip` may leave
    # it out), and the first flights' frames in the MCAP log; verify: declared arrival ends a flight
    foreach: {plain: {}, centroid: {params: [evaluate.hard_heldout_per_branch, evaluate.mcap_episodes],
        optional_deps: [failures.hard], outs: {mcap: eval.mcap}},
      verify: {params: [verify.threshold, verify.consecutive]}}}
  # beyond the paper: dagger@centroid and dagger@verify on the verification regimes' starts
  eval_verify: {run: stages.eval_flights:fly_verification, files: [$clipseg],
    params: [evaluate.queries, evaluate.unseen_per_object, $flight, expert.altitude_band_m, expert.clearance_m,
      verify.threshold, verify.consecutive, verify.search_per_object, verify.distractor_per_object,
      verify.absent_per_query],
    deps: [dagger@centroid.weights, dagger@centroid.config, dagger@verify.weights, dagger@verify.config, $flight_inputs],
    outs: {episodes: episodes.parquet}}
  # each IQL policy's flights: an IQL ablation recomputes only the flights of what it changed
  eval_iql: {run: stages.eval_flights:fly_iql, files: [$clipseg], foreach: [full, head],
    params: [evaluate.queries, evaluate.unseen_per_object, evaluate.hard_heldout_per_branch, $flight],
    deps: [iql@${variant}.weights, iql@${variant}.config, $flight_inputs], optional_deps: [failures.hard],
    outs: {episodes: episodes.parquet}}
  # the best Table-1 policy (by seen success) again, on the oracle heatmaps; optional: each Table-1
  # policy the run has, its flights (for the seen success) and its weights
  eval_oracle: {run: stages.eval_flights:fly_oracle, params: [$table1, evaluate.oracle_backend], files: [$clipseg],
    deps: [$flight_inputs], outs: {episodes: episodes.parquet},
    optional_deps: [eval_bc@*.episodes, eval_dagger@plain.episodes, eval_dagger@centroid.episodes, bc@plain.weights,
      bc@plain.config, bc@centroid.weights, bc@centroid.config, dagger@plain.weights, dagger@plain.config,
      dagger@centroid.weights, dagger@centroid.config]}
  # one episodes table (and the MCAP log) from the evaluation's stages, judged under each protocol; the
  # protocols are read here only, so a protocol added or changed re-flies nothing
  evaluate: {run: stages.evaluate:run, params: [evaluate.protocol], deps: [eval_oracle.episodes],
    outs: {episodes: episodes.parquet, mcap: eval.mcap},
    optional_deps: [eval_bc@*.episodes, eval_dagger@*.episodes, eval_dagger@centroid.mcap, eval_iql@*.episodes,
      eval_verify.episodes]}
  report: {run: stages.report:run, publish: reports/latest,  # copied there after every run, cached or not
    params: [report, camera, perception.eval_backend, verify.search.yaw_rate_rps, expert.nbranches, iql.steps_full,
      iql.steps_head], deps: [evaluate.episodes, $scene, heatmaps.heatmaps, augment.samples, perception_train.metrics],
    optional_deps: [dagger@plain.rounds, dagger@centroid.rounds, bc@plain.curves, bc@centroid.curves,
      dagger@centroid.weights, iql@full.weights, iql@head.weights],
    outs: {report: report.md, outcomes: outcomes.png, dagger_curve: dagger_curve.png, trajectories: trajectories.png,
      heatmaps: heatmaps.png, failures: failures.png, bc_loss: bc_loss.png, search_tracks: search_tracks.png}}
