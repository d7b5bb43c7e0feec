# The MPC baseline of auv_mpc.yaml solved by real-time iteration (one SQP step per control step, CasADi sqpmethod
# with the QP solver qrqp, warm-started from the shifted previous solution): the fastest MPC of the same problem.
name: auv_mpc_rti
seed: 0
mode: model_based

problem:
  Q: [0.5, 1.0]
  R: [1.0]
  beta: 0.014
  gamma: 0.95
  input_bound: [0.79]
  omega_max: 0.05
  state_constraints:
    - {name: psi, index: 0, bound: 0.348, kind: hard}
    - {name: r, index: 1, bound: 0.348, kind: hard}
  x0: [0.3, -0.3]
  omega_low: [-0.348, -0.348]
  omega_high: [0.348, 0.348]

mpc:
  solver: rti              # one SQP iteration per step (ipopt: solved to tolerance)
  horizon: 60              # the same horizon, bounds and terminal cost as auv_mpc.yaml
  terminal_cost: lqr
  warm_start: true

eval_steps: 300
