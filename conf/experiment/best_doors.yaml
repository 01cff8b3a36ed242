# @package _global_
# The five doors of Table I (and the swing door with 7x the data) with the changes that helped
# in docs/beyond.md, on the paper's data budget:   python -m pipeline +experiment=best_doors
#   - directed exploration: each babbling force held for 20 samples (100 ms) instead of 10,
#     so more data sets reach the open position;
#   - early stopping: the policy after one step of policy iteration (one improvement of
#     pi_0 = 0). Later iterates oscillate and lose the open door (sens_doors_iter1 in
#     reports/README.md; the 20-iterate row with Bellman-residual selection in reports/beyond.md).
#     The fits therefore never report converged.
# The 100 % success target is NOT met (docs/beyond.md, reports/beyond.md).
experiment: best_doors
data:
  hold: 20
model:
  max_iter: 1
tasks:
  - {task: door_pull}
  - {task: door_push}
  - {task: door_pull_closer}
  - {task: door_push_obstacle}
  - {task: door_swing}
  - {task: door_swing, label: door_swing_extra, overrides: [data.n_episodes=35]}
