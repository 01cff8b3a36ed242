# LWLSPI hyper-parameters: every switch of lwlspi.LWLSPI, typed by pipeline.params.LWLSPIConfig
# (a misspelt key or a value of the wrong type is refused before anything runs). The defaults are
# Algorithm 1 of the paper; the paper's per-task values come from the task file. docs/lwlspi.md
# describes each switch, docs/departures.md why the ones beyond the paper exist.
defaults:
  - lwlspi_schema
  - _self_

sigma2: ${task.model.sigma2}   # width of the Gaussian weights w_k(y) = exp(-|y - c_k|^2 / 2 sigma2); a list = one per obs. dimension
w_min: ${task.model.w_min}     # a new local model wherever no model is activated above w_min
gamma: ${task.model.gamma}     # discount factor, in [0, 1)
gamma_period: ${task.model.gamma_period}  # seconds gamma applies to; null = per sample.
                                          # Otherwise the learner gets gamma ** (dt / gamma_period).
max_iter: 20                   # policy-iteration sweeps
tol: 1.0e-06                   # stop when theta changes less than this (relative)
ridge: 1.0e-08                 # relative to diag(A^phi) (docs/departures.md)
policy_improvement: box        # box | clip: how eq. (18) is kept inside [u_min, u_max]
initial_policy: null           # null = pi_0(y) = 0
u_min: null                    # null = the system's (or the dataset's) action bounds
u_max: null
normalise_weights: true        # normalised weights in (13) (false: raw activations)
min_weight: null               # data weight below which a model is rank-deficient (null = M)
singular: lstsq                # lstsq | solve: a rank-deficient A_k gets the minimum-norm solution, or fails
rcond: 1.0e-10                 # relative singular-value cutoff of lstsq
accumulation: matmul           # matmul | einsum: how the LSTD sums are formed (same result)
stop_on_cycle: false           # stop when the policy revisits an earlier iterate
damping: 0.0                   # averaged policy updates: theta = (1 - damping) theta_new + damping theta_old
select_iterate: last           # last | train | heldout: which iterate is kept
holdout_fraction: 0.2          # share of transitions held out for select_iterate=heldout
obs_scale: null                # null | std: standardise observations before placing the fields
evaluation: local              # local | blended: each model's own LSTD, or the blended successor value
on_divergence: fallback        # fallback | raise: a non-finite iterate keeps the last finite one (converged false), or fails
max_memory: 2GB                # null = one pass in memory; else the fit accumulates over chunks within this budget
n_jobs: 1                      # threads over chunks (-1: all cores); the same bytes for every n_jobs (not in the cache key)
spill_dir: auto                # chunked path: a folder for the weights the memory cache cannot hold, read back instead of recomputed (auto: the temp folder, if on a disk with room; null: recompute them; same bytes; not in the cache key)
mirror: null                   # null | [S_y, S_u]: a known reflection symmetry (signs); fit on the data and their mirror images (2x the fit time)
