"""Baselines against which SADP is compared: nonlinear MPC (CasADi + IPOPT) and the plant's reference optimum."""
