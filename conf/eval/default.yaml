# Evaluation of the learnt policy from the system's test starts (sims.test_starts()).
duration: ${task.eval.duration}  # seconds per test run
control_every: 1        # query the policy every this many samples
per_iteration: false    # also evaluate model.policy_at(i) for every iteration i (Fig. 3c)
save_rollouts: true     # keep the test trajectories (states, actions, costs) as .npy
holdout_fraction: 0.2   # task=from_dataset: share of episodes held out for the TD error
