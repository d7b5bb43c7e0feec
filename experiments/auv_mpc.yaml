# Nonlinear MPC baseline on the AUV course dynamics (paper Section V, Fig. 7): CasADi + IPOPT, prediction model
# eq. (67), the problem of auv_model_based.yaml; the mpc section's defaults (horizon, LQR terminal cost, warm start).
name: auv_mpc
mode: model_based
