# The MPC baseline of auv_mpc.yaml solved by real-time iteration (one SQP step per control step, CasADi sqpmethod
# with the QP solver qrqp, warm-started from the shifted previous solution): the fastest MPC of the same problem,
# with the same horizon, bounds and terminal cost as auv_mpc.yaml (the defaults).
name: auv_mpc_rti
mode: model_based

mpc:
  solver: rti              # one SQP iteration per step (ipopt: solved to tolerance)
