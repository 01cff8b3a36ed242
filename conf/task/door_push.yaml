# Push-door: opens outwards, 0 < q < 2/3 pi. Sec. IV-B.
name: door_push
source: simulator
system: door_push
params: {}
data:
  n_episodes: 5     # 5 trajectories x 3 s at 200 Hz = 3000 samples, u ~ U[-25, 25] N
  n_steps: 600
  hold: 10          # NOT the paper (1): each babbling force is held 10 samples (50 ms); see docs/pipeline.md
model:
  sigma2: 1.5
  w_min: 0.3
  gamma: 0.9
  gamma_period: 0.05  # NOT the paper (per sample): gamma per 50 ms, i.e. 0.9 ** (dt / 0.05) per sample
eval:
  duration: 3.0     # one test run from the closed door at rest (the paper gives no length)
