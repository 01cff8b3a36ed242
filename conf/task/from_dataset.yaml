# Your own recorded transitions, no simulator:
#   python -m pipeline task=from_dataset data.path=FILE.parquet model.sigma2=... model.w_min=... model.gamma=...
# (an .mcap log is read through pipeline.data.mcap_io.import_mcap with the topic mapping data.mcap).
# The model widths depend on the scale of your observations, so they are required here.
name: from_dataset
source: dataset
system: null
params: {}
data:
  n_episodes: null  # not used: every episode of the file is used
  n_steps: null
  hold: null
model:
  sigma2: ???
  w_min: ???
  gamma: ???
  gamma_period: null
eval:
  duration: null    # no simulator: offline diagnostics only
