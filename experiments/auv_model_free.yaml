# SADP on the AUV course dynamics (paper Section V), model-free: learning sees only the buffer D_M. The problem
# and D_M are the defaults (the paper's; the discount: docs/design.md).
name: auv_model_free

training:
  constraint_worker: true  # the J_c fit in a worker process beside PEV (bit for bit the same run on the second
                           # core: the learner waits 0.3 s per PI iteration for it instead of 1.3, measured)
  initial_q_scale: 100     # a harder initial brake than the default 30: robustly safe on 96.6 % of the kernel
  constraint_pool: 16384   # buffer states tried as constraint states: dense enough to pin the policy near the
                           # edge of the viability kernel, where the learned J_c is least accurate
  select: state_cost       # the iterate of lowest predicted cost (learned model) over 256 constraint states, each
                           # relative to the initial policy's: SADP's own +3.31 / +3.74 / +3.14 % against the last
                           # iterate's +3.55 / +3.96 / +3.14 % (seeds 0 / 1 / 2; docs/experiments.md)
networks:
  actor: [32, 32]          # as the model-based file's, for the Lagrangian PIM (docs/experiments.md)
  critic: [32]             # SADP's own mean gap +3.55 / +3.96 / +3.14 % against +3.66 / +5.72 / +3.24 % with the
                           # paper's 16 units (seeds 0 / 1 / 2 on one D_M; docs/experiments.md)
constraint:
  # The PIM constraint uses the learned J_c network only. Its error (mean ~0.008 against plant rollouts) is
  # absorbed by a margin: J_c <= -0.015 (h units, 0.005 rad inside the box) at the constraint states. The margin
  # costs the optimum 0.85 % on average over the kernel (1.2 % at -0.02); SADP's own mean gap +3.65 / +3.24 / +3.01 %
  # against -0.02's +4.23 / +6.60 / +3.43 %, 3 / 2 / 1 of 1000 disturbed runs failing (-0.01: +3.07 / +2.70 /
  # +3.49 %, 9 / 2 / 1 failing; docs/experiments.md). States the initial policy keeps within +0.02 are constraint
  # states too (admission): the ratchet holds those above the tolerance at their current J_c, so the states at the
  # edge of the viable set keep their braking.
  tolerance: -0.015
  admission: 0.02
  ratchet_slack: 0.0
  gamma_c: 1.0             # every step in the box, and the max over the horizon nearly exact: as the model-based
  temperature: 0.0005      # file's
  slope_weight: 0.05       # the fit matches the network's action slope too, which the PIM moves along: SADP's own
                           # mean gap +4.01 / +3.68 / +3.53 % (fit steps 300) against +9.0 / +7.1 / +6.7 % at the
                           # best values-only setting (seeds 0 / 1 / 2; docs/experiments.md)
  steps: 200               # Adam steps of the fit per PI iteration, which is the iteration's critical path (SADP's
                           # own at 300: +4.01 / +3.68 %, 1 / 0 of 1000 failing; at 200: +3.58 / +4.21 %, 4 / 2;
                           # seeds 0 / 1)
pim:
  method: lagrangian       # one multiplier per constraint state, as in the model-based file (the trust region with
  actor_steps: 30          # the same slopes: +8.57 % against +4.01 %, seed 0)
  actor_lr: 0.01
  proximal: 0.3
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
  rounds: 3                # the failing starts stall after three rounds (18, 18, 18 of 2560 in rounds 3-5, two runs)
  tolerance: 0.0           # the learned model's own rollouts need no margin for a network's error
  temperature: 0.0005      # the max over the horizon nearly exact
  gamma_c: 1.0             # every step in the box, no CBF decay
