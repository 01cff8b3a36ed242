# @package _global_
# Sensitivity (reports/README.md): the literal solve of (14), theta_k = A_k^-1 b_k: no ridge
# (model.ridge=0) and a plain LU solve (model.singular=solve; the SVD only where LU fails),
# instead of our relative ridge 1e-8 and the rank-revealing solve with rcond 1e-10. (The
# systems are Jacobi-scaled either way: without a ridge that changes only the rounding.)
#   python -m pipeline +experiment=sens_pendulum_solve
experiment: sens_pendulum_solve
description: "pendulum literal solve of (14): no ridge, LU (model.ridge=0 model.singular=solve)"
model:
  ridge: 0.0
  singular: solve
