# singer's configuration. Groups: profile (scale), executor (where ctx.map runs),
# scene (room | ply), perception (heatmap backend). Profiles come last so they win.
defaults:
  - _self_
  - executor: local
  - scene: room
  - perception: learned
  - profile: small

seed: 0
# Torch threads of the training stages (perception_train, bc, dagger, iql). Results repeat for a
# given count, not across counts (float sums split by thread), so it is in those stages' keys.
# engine.jobs x torch_threads should not exceed the cores: an oversubscribed OpenMP pool spins
# (measured 60x slower on 2 cores, OMP_WAIT_POLICY=PASSIVE included).
torch_threads: 2

engine:
  strict_env: false         # true: third-party package versions the stage imports enter its cache key
  jobs: 1                   # stages run at once: independent ones (bc@plain, bc@centroid) in child processes
  skip: []                  # stages to leave out, e.g. [search, failures]: a stage needing a left-out stage's output
                            # is left out too, unless pipeline.yaml lists that dep in `optional_deps`; keys unchanged

# A shared remote cache (docs/cluster.md). Not in any key: where a result was computed or cached does
# not change what it is. Credentials come from the environment (AWS_ACCESS_KEY_ID, ...) or a profile.
store:
  remote: null               # s3://BUCKET/PREFIX
  endpoint: null             # an S3-compatible server (SeaweedFS, MinIO): http://host:8333; null: AWS_ENDPOINT_URL or AWS
  profile: null
  region: null
  fetch: true                # a stage whose key has a complete remote record is downloaded, not computed
  push: "off"                # off | on_success: push every stage that ran (blobs first, the record last)
  timeout_s: 5.0

collision:
  voxel_m: 0.05
  opacity_min: 0.3
  outlier_neighbors: 50
  outlier_sigma: 2.0

sim:
  collision_radius_m: 0.15
  success_distance_m: 2.0
  sensor_noise_std: 0.0      # std of position/velocity noise on the state the policy sees
  model_noise_std: 0.0       # std of acceleration noise in the plant
  max_time_s: 24.0           # episode time limit

rollout:
  batch_size: 8              # drones flown in lockstep per batch (cut from the jobs sorted by identity): 8 keeps
                             # both workers busy on a DAgger round of 16 rollouts
  eval_batch_size: 32        # the same in evaluate (~180 flights per policy): bigger batches, ~25 % more steps/s
  runtime: torch             # the networks' engine in every flight (dagger, failures, evaluate): torch | onnx
                             # (ONNX Runtime: docs/deploy.md, "ONNX Runtime in the loop")

camera:
  width: 64                  # policy input resolution; renders for the policy use it
  height: 36
  mcap_width: 160            # frames logged to MCAP for Foxglove
  mcap_height: 90

expert:
  nbranches: 110             # per target
  altitude_band_m: [1.0, 1.4]  # the camera sees +-21 deg vertically: low objects drop out of view higher up
  clearance_m: 0.45
  merge_distance_m: 0.25
  edge_resolution_m: 0.1
  rrt_iterations: 4000
  min_reference_clearance_m: 0.3
  speed_mps: 1.0
  hover_s: 2.0
  unseen_per_object: 11
  mcap_every: 5              # log every 5th control step's frame to expert.mcap
  batch: 8                   # branches per cached sub-step
  mpc:
    horizon: 40
    solver: sqpmethod

augment:
  reps: 4
  pos_m: 0.4
  vel_mps: 0.4
  quat: 0.2
  mass_frac: 0.3
  thrust_frac: 0.3
  batch: 8                   # rollouts per cached sub-step

policy:
  image_kind: heatmap        # heatmap (turbo, as SINGER) | rgb
  centroid: true
  arrival: false             # an arrival output beside the command (declared arrival); dagger@verify sets it

verify:                      # beyond the paper: search when the target is out of sight, declared arrival
  search:                    # the expert's convention while the target is not in view
    yaw_rate_rps: 0.6        # turn rate (about 10 s a full turn), holding position and altitude
    direction: 1             # +1 counter-clockwise seen from above, -1 clockwise
    confirm_frames: 3        # steps in a row with the target in view before it plans and flies
  demos_per_object: 12       # search demonstrations per object (the search stage): starts with the target out of view
  absent_demos_per_query: 0  # search stage: demos per absent query (nothing to find: hold and turn), none by default
  absent_demo_turns: 1.25    # how long each of those turns in place, in full turns
  arrival_weight: 1.0        # weight of the arrival BCE beside the command MSE (bc@verify, dagger@verify)
  threshold: 0.5             # arrival probability that counts as "I am there"
  consecutive: 5             # steps in a row above it before the policy's episode ends
  search_rollouts_per_round: 8  # dagger@verify: rollouts per round from search starts, besides the branch rollouts
  search_per_object: 30      # evaluate: `search` regime starts per object
  distractor_per_object: 10  # evaluate: `distractor` regime starts per object (facing a look-alike)
  absent_per_query: 10       # evaluate: `absent` regime flights per query naming nothing in the scene

bc:
  epochs: 150
  history_epochs: 20
  lr: 1.0e-4
  batch_size: 64
  val_fraction: 0.15
  precision: auto            # auto = bf16 autocast + channels_last where the CPU supports bf16 (AMX / AVX-512
                             # BF16), else fp32 | fp32 | bf16 (an error where unsupported)

dagger:
  rounds: 12
  epochs: 10
  lr: 2.0e-5
  rollouts_per_round: 30
  val_rollouts: 15
  beta: 0.0                  # probability that the expert executes; 0 = pure policy (the paper's text)
  beta_schedule: constant    # off | constant (beta every round) | exponential (beta x beta_decay^(round-1)) | linear
  beta_decay: 0.92
  # Which visited states keep their expert label: all (singer) | deviation (the code behind the paper's numbers:
  # more than annotate_deviation_m / _deg off the reference or within annotate_near_goal_m of the target, none
  # from the first goal entry on)
  annotate: all
  annotate_deviation_m: 0.3
  annotate_deviation_deg: 15.0
  annotate_near_goal_m: 5.0
  # The best-round rollback's starts: disjoint (perturbed training-branch starts no evaluation flies) |
  # test_subset (the evaluation's own first seen starts, as the reference code likely chose them)
  validation: disjoint
  protocol: paper_text       # how validation flights are judged (a built-in protocol, docs/evaluation.md)
  patience: null             # stop after this many rounds without a better validation (null: every round)
  precision: auto            # as bc.precision

failures:
  max_hard: 17               # hard branches kept (the paper's 17)
  protocol: paper_text       # what counts as a failure and where an episode ends (a built-in protocol)

iql:
  mode: full                 # full = the whole command head; head = its output layer only
  steps_full: 100000
  steps_head: 10000
  expectile: 0.9
  temperature: 0.1
  gamma: 0.99
  tau: 0.005
  batch_size: 256
  lr: 3.0e-4

evaluate:
  queries: null              # a list of target queries to evaluate; null = every target of the scene
  seen_per_object: 50
  unseen_per_object: 11
  mcap_episodes: 6
  oracle_backend: similarity
  hard_heldout_per_branch: 3 # fresh start perturbations per hard branch (new identities): Table 3 without the
                             # selection bias of re-flying the very starts where DAgger failed
  seen_branches: null        # seen starts cycle over each target's first N training branches (null: all); the
                             # scale study sets 12, so runs at 12, 36 and 110 branches fly the same seen starts
  seen_start: perturbed      # perturbed (each start perturbed by its identity) | exact (the branch's first state,
                             # as the code behind the paper's numbers flew them)
  # How each flight is judged (docs/evaluation.md): `paper_text` (the paper's text: final state within
  # 2 m with the target in view, the flight's 1.5x limit, ended once settled at the goal) and
  # `reference` (the code that made the paper's numbers: first entry within r1 + 0.3 m before any
  # collision, the branch's duration rounded to whole seconds, field of view not enforced). A name or
  # a mapping (name, horizon, success, collision, fov, radius, radius_plus_m, settle, yaw_limit_deg,
  # desc); the first is the report's headline. Only `evaluate` reads it, after the flights: adding or
  # switching one recomputes the tables, never a flight.
  protocol: [paper_text, reference]

report:
  examples: 4
