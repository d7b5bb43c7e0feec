# SADP model-free with Monte-Carlo targets: PEV and J_c targets from on-policy rollouts on the MuJoCo plant
# started at buffer states (no learned model, no analytic model).
name: auv_model_free_mc
seed: 0
mode: model_free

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
  targets: monte_carlo     # rollouts on the plant itself, started at buffer states
  batch: 256               # plant rollouts cost 40 MuJoCo substeps per step: a small batch per PI iteration
  initial_q_scale: 100     # as in auv_model_free.yaml
  select: model_cost       # as in auv_model_free.yaml; the prediction from x0 is a rollout on the plant here
  constraint_pool: 16384   # as in auv_model_free.yaml
pev:
  n_p: null                # Monte-Carlo returns (Remark 8): rollouts until gamma^T < 1e-4 (180 steps), no bootstrap
constraint:
  tolerance: -0.02        # margin for the learned J_c's error, as in auv_model_free.yaml
  admission: 0.02
  ratchet_slack: 0.002
pim:
  initial_share: 0.5       # as in auv_model_free.yaml
  max_infeasible: 20
  cut_rounds: 2             # pieces that rise above their bound outside the bundle join it (the pool is large)
