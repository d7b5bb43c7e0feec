# SADP on the AUV course dynamics (paper Section V), model-based: targets and gradients through eq. (67). The
# problem and D_M are the defaults (the paper's; the discount: docs/design.md).
name: auv_model_based
mode: model_based

networks:
  actor: [32, 32]          # with the Lagrangian PIM: SADP's own mean gap +3.45 % against +6.34 % for 2-16-1 (seed 0)
constraint:
  gamma_c: 1.0             # every step in the box: the optimum's J_c is then within its bound at every constraint
  temperature: 0.0005      # state (at gamma_c 0.3 and 0.002 it is above at 875 of 3222, docs/experiments.md)
pim:
  method: lagrangian       # one multiplier per constraint state: SADP's own mean gap over 200 states +3.45 / +4.64 /
                           # +6.07 % against +8.52 / +6.49 / +9.40 % with the trust-region step, which stalls
  actor_steps: 30          # Adam steps per PIM (60: +4.70 % against +4.30 %, seed 0, docs/experiments.md)
  actor_lr: 0.01           # chosen with the 2-32-32-1 actor (lr 0.03 went with 2-16-1; docs/experiments.md)
  proximal: 0.3            # SADP's own mean gap +3.84 / +4.25 / +4.33 % against +4.95 / +5.01 / +4.65 % at 1.0 (and
                           # +4.98 % at 0.1, seed 2; 40 PI iterations, docs/experiments.md)
pev:
  minibatch: 4096          # PEV's Adam steps on 4096 tuples, not 1024: less noise in the critic, which limits the PI
                           # (SADP's own +4.02 / +3.34 / +3.49 % against +3.67 / +3.42 / +4.73 %, seeds 0 / 1 / 2 on
                           # one D_M; docs/experiments.md)
training:
  pi_iterations: 80        # the PIM still improves after 60: SADP's own +3.67 / +3.83 % against +4.00 / +4.00 %
                           # (seeds 0 / 2; after 40 +4.43 % on seed 0, docs/experiments.md)
  select: state_cost       # the iterate of lowest predicted cost (eq. (67)) over 256 constraint states, each relative
                           # to the initial policy's: SADP's own +3.87 / +3.39 / +3.49 % against the last iterate's
                           # +4.02 / +3.34 / +3.49 % (seeds 0 / 1 / 2; docs/experiments.md)
refine:
  # Beyond the paper: after SADP, a 2-64-64-1 actor fitted to open-loop optimal trajectories through eq. (67)
  # from 1024 viable states and 1536 states of Omega, each start's box tightened where the actor's closed loop
  # (J_c by eq. (67)'s rollouts) ends above its bound (sadp/refine.py); figures: docs/experiments.md.
  method: trajectories
  steps: 50                # iLQR iterations at most of each round's trajectories (most starts converge in 20)
  starts: 1024
  omega_starts: 1536       # the box's edge in every direction of motion (0 failing where 1024 starts alone fail 2 / 3)
  hidden: [64, 64]
  tolerance: 0.0           # eq. (67)'s own rollouts, with the Omega starts no margin for its error (0 / 0 failing of
                           # 4000 at 0 and at -0.01, mean gap 1.00 / 1.00 % against 1.61 / 1.61 %, seeds 0 / 1)
  margin: 0.0025           # eq. (67)'s optimum is not the plant's: the ride closer to the bound (seed 0: max gap
                           # 9.7 % against 10.3 % at the default 0.005, 0 failing both; docs/experiments.md)
  temperature: 0.0005      # the max over the horizon nearly exact
  gamma_c: 1.0             # the check asks what the trajectories keep, every step in the box (L-BFGS trajectories,
                           # seeds 0 / 1: failing 2 / 3 of 4000 and mean gap 1.59 / 1.83 % against 3 / 5 and 1.72 /
                           # 2.04 % at 0.3)
