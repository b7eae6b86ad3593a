# @package _global_
# For tests: every stage in well under three minutes.
profile_name: tiny
camera: {width: 48, height: 32, mcap_width: 64, mcap_height: 36}
scene: {density: 0.5}
expert: {nbranches: 2, unseen_per_object: 1, rrt_iterations: 800, batch: 2}
augment: {reps: 1, batch: 2}
bc: {epochs: 2, history_epochs: 1}
dagger: {rounds: 1, epochs: 1, rollouts_per_round: 3, val_rollouts: 3}
failures: {max_hard: 2}
iql: {steps_full: 100, steps_head: 50, batch_size: 64}
evaluate: {seen_per_object: 1, unseen_per_object: 1, mcap_episodes: 2}
perception: {train: {frames: 120, epochs: 2}}
sim: {max_time_s: 12.0}
# One torch thread: at this size a second thread costs more than it gives (bc@plain 1.2 s on 1
# thread, 3.0 s on 2, idle machine), and the tests run two tiny pipelines at once (two xdist
# workers), where two threads each would oversubscribe the two cores.
torch_threads: 1
verify: {demos_per_object: 1, search_rollouts_per_round: 1, search_per_object: 1, distractor_per_object: 1, absent_per_query: 1}
