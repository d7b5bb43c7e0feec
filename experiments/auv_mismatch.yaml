# Model mismatch (Remark 10): the plant differs from eq. (67). Model-free SADP learns from this plant's data;
# model-based SADP (mode: model_based) keeps eq. (67). benchmarks/mismatch.py sweeps the overrides and both modes.
name: auv_mismatch
seed: 0
mode: model_free

plant:
  overrides:               # multiplicative changes to the MJCF constants, unknown to the learner
    damping_scale: 0.7
    rudder_gain_scale: 0.7
    added_mass_scale: 1.0

problem:
  Q: [0.5, 1.0]            # eq. (3), diag(Q)
  R: [1.0]                 # eq. (3)
  beta: 0.014              # eq. (3)
  # The paper does not state the discount. With gamma = 0.95 the unconstrained optimum from x0 overshoots to
  # psi = -0.45 (measured: -0.450 on the MuJoCo plant, -0.458 on eq. 67), so the state constraint |psi| <= 0.348
  # is active -- the case the paper is about. With gamma >= 0.98 the optimum stays inside the box by itself.
  gamma: 0.95
  input_bound: [0.79]      # |u| <= 0.79 rad = 45 deg
  omega_max: 0.05          # |w| <= omega_m, bound of the disturbance policy
  state_constraints:       # |x_i| <= 0.348 rad (rad/s) = 20 deg
    - {name: psi, index: 0, bound: 0.348, kind: hard}
    - {name: r, index: 1, bound: 0.348, kind: hard}
  x0: [0.3, -0.3]
  omega_low: [-0.348, -0.348]
  omega_high: [0.348, 0.348]

data:
  transitions: 100000      # M (paper: 1e5)
  episode_steps: 20
  parallel: 5000
  threads: 2
  behaviour: uniform
  disturbance: {kind: uniform, amplitude: 0.05}

eval_steps: 300

training:
  constraint_pool: 16384
  select: model_cost       # the iterate with the lowest predicted cost from x0 (this study's setting; the paper
                           # experiments return the last, docs/results.md)
constraint:
  tolerance: -0.02         # margin for the learned J_c's error, as in auv_model_free.yaml
  ratchet_slack: 0.002
pim:
  max_infeasible: 20
  cut_rounds: 2             # pieces that rise above their bound outside the bundle join it (the pool is large)
