# Pendulum swing-up, Sec. IV-A. The values under data/model/eval are this task's defaults;
# the groups of the same name read them (e.g. model.sigma2: ${task.model.sigma2}).
name: pendulum
source: simulator   # simulator | dataset
system: pendulum    # the sims system to build
params: {}          # overrides of the system's physical parameters (sims params dataclass fields)
data:
  n_episodes: 20    # 20 trajectories x 10 s at 40 Hz = 8000 samples
  n_steps: 400
  hold: 1           # a fresh torque tau ~ U[-5, 5] every sample, as in the paper
model:
  sigma2: 0.125
  w_min: 0.03
  gamma: 0.85
  gamma_period: null  # gamma applies per sample (40 Hz), as in the paper
eval:
  duration: 10.0    # seconds per test run, from the 10 test starts of sims
