# @package _global_
# The default `make run`: the whole paper pipeline on a 2-core CPU in minutes.
profile_name: small
camera: {width: 64, height: 36}
expert: {nbranches: 8, unseen_per_object: 4, rrt_iterations: 3000}
augment: {reps: 4}
bc: {epochs: 8, history_epochs: 4}
dagger: {rounds: 3, epochs: 10, rollouts_per_round: 12, val_rollouts: 9}
failures: {max_hard: 8}
iql: {steps_full: 3000, steps_head: 1000}
evaluate: {seen_per_object: 8, unseen_per_object: 4}
perception: {train: {frames: 900, epochs: 10}}
