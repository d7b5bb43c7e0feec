# SADP on the AUV course dynamics (paper Section V), model-based: targets and gradients through eq. (67).
name: auv_model_based
seed: 0
mode: model_based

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

networks:
  actor: [32, 32]          # with the Lagrangian PIM: SADP's own mean gap +3.45 % against +6.34 % for 2-16-1 (seed 0)
constraint:
  gamma_c: 1.0             # every step in the box: the optimum's J_c is then within its bound at every constraint
  temperature: 0.0005      # state (at gamma_c 0.3 and 0.002 it is above at 875 of 3222, docs/results.md)
pim:
  method: lagrangian       # one multiplier per constraint state: SADP's own mean gap over 200 states +3.45 / +4.64 /
                           # +6.07 % against +8.52 / +6.49 / +9.40 % with the trust-region step, which stalls
  actor_steps: 30          # Adam steps per PIM
  actor_lr: 0.01
refine:
  # Beyond the paper: after SADP, a 2-64-64-1 actor fitted to open-loop optimal trajectories through eq. (67)
  # from 1024 viable states and 1536 states of Omega, each start's box tightened where the actor's closed loop
  # (J_c by eq. (67)'s rollouts) ends above its bound (sadp/refine.py); figures: docs/results.md.
  method: trajectories
  steps: 50                # iLQR iterations at most of each round's trajectories (most starts converge in 20)
  starts: 1024
  omega_starts: 1536       # the box's edge in every direction of motion (0 failing where 1024 starts alone fail 2 / 3)
  hidden: [64, 64]
  tolerance: 0.0           # eq. (67)'s own rollouts, with the Omega starts no margin for its error (0 / 0 failing of
                           # 4000 at 0 and at -0.01, mean gap 1.00 / 1.00 % against 1.61 / 1.61 %, seeds 0 / 1)
  margin: 0.0025           # eq. (67)'s optimum is not the plant's: the ride closer to the bound (seed 0: max gap
                           # 9.7 % against 10.3 % at the default 0.005, 0 failing both; docs/results.md)
  temperature: 0.0005      # the max over the horizon nearly exact
  gamma_c: 1.0             # the check asks what the trajectories keep, every step in the box (L-BFGS trajectories,
                           # seeds 0 / 1: failing 2 / 3 of 4000 and mean gap 1.59 / 1.83 % against 3 / 5 and 1.72 /
                           # 2.04 % at 0.3)
