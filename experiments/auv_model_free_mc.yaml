# SADP model-free with Monte-Carlo returns: the critic and the J_c network fitted to the returns and CBF
# aggregates of on-policy episodes on the MuJoCo plant, kept in bounded replay buffers (sadp/returns.py). No learned
# model, no analytic model, no refinement (it differentiates through a model).
name: auv_model_free_mc

training:
  targets: monte_carlo
  initial_gain: [[5.0, 10.0]]  # the initial law u = -0.79 tanh(K x / 0.79), a given hard brake (no model to design
                               # one from): round numbers of the order of the LQR gains of the other modes
                               # (Q x 100 on eq. (67): [4.6, 10.5]); the run measures which states it keeps
  pool_states: omega        # constraint states drawn in Omega: an episode can start there (not mid-way in D_M)
  # constraint_pool stays at the default 4096: each pool state costs 2 x 25 plant steps under the initial policy
  # (205k transitions)
  # the last iterate is returned (the default): the cheapest predicted from x0 (select: model_cost) gave the same
  # +21.4 / +83.4 % over 200 kernel states (seeds 0 / 1), and with the Lagrangian PIM the initial brake (+235 %)
constraint:
  tolerance: -0.02          # margin for the learned J_c's error, as in auv_model_free.yaml
  expectile: 0.8            # an upper-expectile fit: each constraint state's episode is ~25 iterations old on average
                            # and the network errs low between them (seed 0: 1 of 4000 failing against 73 at 0.5)
  admission: 0.02
  ratchet_slack: 0.002
returns:
  episodes: 128             # new value episodes per PI iteration (3840 plant steps), each fit on the last 6 iterations'
  capacity: 768             # (seed 0, with pev.max_iters 5: +11.6 % mean gap over 32 states against +19.6 % with 256
                            # per iteration kept 4 and max_iters 10; docs/experiments.md)
pev:
  max_iters: 5              # inner PEV iterations per PI iteration (the targets move with the bootstraps; see above)
pim:
  max_infeasible: 20       # from the first model-free runs with the trust-region PIM, not re-measured
  cut_rounds: 2             # pieces that rise above their bound outside the bundle join it (the pool is large)
