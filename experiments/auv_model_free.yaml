# SADP on the AUV course dynamics (paper Section V), model-free: learning sees only the buffer D_M. The problem
# and D_M are the defaults (the paper's; the discount: docs/design.md).
name: auv_model_free

training:
  constraint_worker: true  # the J_c fit in a worker process beside PEV (bit for bit the same run; it hides the fit
                           # where the second core adds throughput: 1.08 against 1.73 s per PI iteration, measured)
  initial_q_scale: 100     # a harder initial brake than the default 30: robustly safe on 96.6 % of the kernel
  constraint_pool: 16384   # buffer states tried as constraint states: dense enough to pin the policy near the
                           # edge of the viability kernel, where the learned J_c is least accurate
constraint:
  # The PIM constraint uses the learned J_c network only. Its error (mean ~0.008, 99th percentile of the
  # under-estimate ~0.03 against plant rollouts) is absorbed by a margin: J_c <= -0.02 (h units, 0.007 rad inside
  # the box) at the constraint states, and a state the network puts above it may rise by at most 0.002 per PIM.
  # States the initial policy keeps within +0.02 are constraint states too (admission): the ratchet holds those
  # above the tolerance at their current J_c, so the states at the edge of the viable set keep their braking.
  tolerance: -0.02
  admission: 0.02
  ratchet_slack: 0.002
pim:
  cut_rounds: 2             # pieces that rise above their bound outside the bundle join it (the pool is large)
refine:
  # Beyond the paper: after SADP, a 2-64-64-1 actor fitted to open-loop optimal trajectories through the learned
  # model (never eq. 67) from 1024 learner-viable states and 1536 states of Omega, each start's box tightened where
  # the actor's closed loop (J_c by the same model's rollouts) ends above its bound (sadp/refine.py); figures:
  # docs/experiments.md.
  method: trajectories
  steps: 50                # iLQR iterations at most of each round's trajectories (most starts converge in 20)
  starts: 1024
  omega_starts: 1536       # the box's edge in every direction of motion: max gap 9.2 / 8.1 / 8.7 % and 0 / 0 / 0 of
                           # 4000 failing (seeds 0 / 1 / 2) against 10.9 / 8.3 / 31.7 % and 1 / 0 / 0
                           # (docs/experiments.md)
  hidden: [64, 64]
  tolerance: 0.0           # the learned model's own rollouts need no margin for a network's error
  temperature: 0.0005      # the max over the horizon nearly exact
  gamma_c: 1.0             # every step in the box, no CBF decay
