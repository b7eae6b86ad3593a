# @package _global_
# The paper's counts: 330 branches, ~158K samples, 150 BC epochs, 12 DAgger rounds,
# 50 seen / 11 unseen rollouts per object, IQL 100K / 10K steps. Meant for a GPU or Ray.
profile_name: paper
camera: {width: 224, height: 224}
expert: {nbranches: 110, unseen_per_object: 11, rrt_iterations: 20000}
augment: {reps: 4}
bc: {epochs: 150, history_epochs: 20}
dagger: {rounds: 12, epochs: 10, rollouts_per_round: 60, val_rollouts: 30}
failures: {max_hard: 17}
iql: {steps_full: 100000, steps_head: 10000}
evaluate: {seen_per_object: 50, unseen_per_object: 11}
perception: {train: {frames: 6000, epochs: 30}}
