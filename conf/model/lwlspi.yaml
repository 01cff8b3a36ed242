# LWLSPI hyper-parameters (lwlspi.LWLSPI); the paper's values come from the task file.
sigma2: ${task.model.sigma2}   # width of the Gaussian weights w_k(y) = exp(-|y - c_k|^2 / 2 sigma2)
w_min: ${task.model.w_min}     # a new local model wherever no model is activated above w_min
gamma: ${task.model.gamma}     # discount factor, in [0, 1)
gamma_period: ${task.model.gamma_period}  # seconds gamma applies to; null = per sample.
                                          # Otherwise the learner gets gamma ** (dt / gamma_period).
max_iter: 20                   # policy-iteration sweeps
tol: 1.0e-06                   # stop when theta changes less than this (relative)
ridge: 1.0e-08
policy_improvement: box        # how eq. (18) is kept inside [u_min, u_max]
initial_policy: null           # null = pi_0(y) = 0
u_min: null                    # null = the system's (or the dataset's) action bounds
u_max: null
extra: {}                      # further documented LWLSPI switches, passed through as keyword arguments
