# SADP model-free with Monte-Carlo returns: the critic and the J_c network fitted to the returns and CBF
# aggregates of on-policy episodes on the MuJoCo plant, kept in bounded replay buffers (sadp/returns.py). No learned
# model, no analytic model, no refinement (it differentiates through a model). Measurements of every setting
# below: docs/experiments.md, "The Monte-Carlo-return mode".
name: auv_model_free_mc

training:
  targets: monte_carlo
  initial_gain: [[5.0, 10.0]]  # the initial law u = -0.79 tanh(K x / 0.79), a given hard brake (no model to design
                               # one from): round numbers of the order of the LQR gains of the other modes
                               # (Q x 100 on eq. (67): [4.6, 10.5]); the run measures which states it keeps
  pool_states: omega        # constraint states drawn in Omega: an episode can start there (not mid-way in D_M)
  constraint_worker: true   # the J_c fit in a worker process beside the value episodes and PEV (bit for bit the same
                            # run on the second core)
  borrow_worker_threads: true  # the PIM and the initialisation on the idle worker's core too: 5.0 -> 4.3 s per
                               # iteration, 55 -> 45 s of initialisation (seed 0, alone); two runs at once then
                               # oversubscribe the 2 cores
  pi_iterations: 60         # the edge states still gain 1-1.5 points of mean gap per ten iterations at 40: +3.64 /
                            # +3.93 % on seeds 1 / 2 against +4.83 / +4.69 % (seconds: half as many again)
  # constraint_pool stays at the default 4096: each pool state costs 2 x 2 x 25 plant steps under the initial
  # policy (the paired episodes of the slopes); the last iterate is returned (the default)
networks:
  actor: [128, 128]         # the edge states, which must brake within a few hundredths of psi of those that need
                            # not, couple less to the pinned ones: mean gap +3.83 / +4.83 / +4.69 % against [32, 32]'s
                            # +7.49 / +6.90 / +4.85 % (seeds 0 / 1 / 2; [64, 64]: +4.99 / +14.3 %)
  constraint_head: sequence # the network predicts h(x_{t+1}) .. h(x_{t+N_c}); J_c is their CBF aggregate, and the
                            # PIM sees each successor's input through it (returns.continuation_steps)
constraint:
  tolerance: -0.02          # margin for the learned J_c's error
  admission: 0.02
  ratchet_slack: 0.0
  gamma_c: 1.0              # every step in the box, the max over the horizon nearly exact: as the other files
  temperature: 0.0005
  slope_weight: 0.05        # the fit matches the plant's dJ_c/du_0 from paired episodes (the first input moved)
returns:
  episodes: 128             # new value episodes per PI iteration (3840 plant steps, twice with the pairs), each fit
  capacity: 768             # on the last 6 iterations'
  value_slope_weight: 0.3   # the critic's action slope matches the paired value episodes' dG/du_0: its slope error
                            # at the last policy 0.33 -> 0.045 against the plant's 0.13 (seed 0), mean gap +22.0 ->
                            # +8.3 % (seed 0; seed 1 +12.2 -> +15.6 %, 1 -> 0 failing)
  continuation_steps: 8     # the PIM's J_c adds the new policy's inputs at 8 successors (C1): the ratchet no longer
                            # drifts (constraint states ending outside the box 601 -> 32, seed 1, all of them
                            # admitted above the tolerance), 0 / 0 of 1000 failing against 9 / 59 without
pev:
  max_iters: 5              # inner PEV iterations per PI iteration (the targets move with the bootstraps)
pim:
  method: lagrangian        # one multiplier per constraint state (the trust-region step held seed 1 at its brake)
  actor_steps: 60           # the Adam steps per PIM: with the [32, 32] actor mean gap +7.49 / +6.90 / +4.85 % against
                            # 30 steps' +6.55 / +15.6 / +12.3 % (seeds 0 / 1 / 2); with [128, 128] (40 iterations)
                            # +3.83 % against +4.57 % (seed 0)
  actor_lr: 0.01
  proximal: 0.3
  max_rise: 0.01            # no state rises far above its bound in one PIM: (C1) is first-order in the move, and
                            # without it some PIMs ended 0.3-0.6 above a bound (the multipliers then pin the policy)
  objective_dtype: float32  # the Adam steps' objective and D in float32 (mixed precision): a late PIM 2.5-2.7 ->
                            # 1.8-2.3 s, about a tenth of an iteration; the gap within the seeds' scatter
  max_infeasible: 20        # from the first model-free runs with the trust-region PIM, not re-measured
  cut_rounds: 2             # (the trust-region PIM's; kept so the measured runs reproduce bit for bit)
