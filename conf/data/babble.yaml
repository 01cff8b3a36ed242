# Exploration data: motor babbling on the task's simulator (or your file, task=from_dataset).
n_episodes: ${task.data.n_episodes}  # trajectories, each from sims' babbling start state
episodes_factor: 1  # multiplies n_episodes, or n_samples if set (Table I's swing door with "a 7-fold increase" uses 7)
n_steps: ${task.data.n_steps}        # samples per trajectory
n_samples: null     # if set: total samples (times episodes_factor; n_episodes is then not used); ceil(n_samples / n_steps) trajectories, the last one cut
hold: ${task.data.hold}              # each uniform-random command is held for this many samples
path: null          # task=from_dataset: a .parquet dataset (pipeline.data.dataset format) or an .mcap log
mcap: {}            # task=from_dataset with .mcap: keyword arguments of pipeline.data.mcap_io.import_mcap (topic mapping)
export: true        # also hard-link each generated data set into ${paths.datasets}/<task>/
