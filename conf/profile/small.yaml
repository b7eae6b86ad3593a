# @package _global_
# The default `make run`: the whole paper pipeline on a 2-core CPU in minutes.
profile_name: small
# Two stages at once (the BC pair, the DAgger pair, expert beside perception_train), one torch
# thread each: on 2 cores a one-thread SqueezeNet trains at 0.75x the two-thread speed, so two
# at once do 1.5x the work (`docs/pipeline.md`). The verify variant (declared arrival: the search
# stage, bc@verify, dagger@verify and its three regimes) would add about 9 minutes to a run
# that must fit in 15, so it is left out here; `singer run engine.skip=[]` or
# `singer study verify` runs it.
engine: {jobs: 2, skip: [search]}
torch_threads: 1
camera: {width: 64, height: 36}
expert: {nbranches: 12, unseen_per_object: 11, rrt_iterations: 3000}
augment: {reps: 4}
# At this scale the paper's lr (1e-4 for BC, 2e-5 for DAgger) barely moves SV-Net off the mean command in
# the epochs a CPU affords; ten times both keeps the paper's BC:DAgger ratio.
bc: {epochs: 10, history_epochs: 4, lr: 1.0e-3}
dagger: {rounds: 5, epochs: 10, rollouts_per_round: 16, val_rollouts: 12, lr: 2.0e-4}
failures: {max_hard: 8}
iql: {steps_full: 3000, steps_head: 1000}
evaluate: {seen_per_object: 50, unseen_per_object: 11}  # the paper's counts
perception: {train: {frames: 1500, epochs: 30}}
