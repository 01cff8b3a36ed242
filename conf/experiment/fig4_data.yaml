# @package _global_
# Fig. 4(a): pendulum cost and t_up against the number of data (trajectories of 400 samples).
#   python -m pipeline -m +experiment=fig4_data        (add launcher=joblib for parallel jobs)
experiment: fig4_data
hydra:
  sweeper:
    params:
      data.n_episodes: 2,5,10,20,30
