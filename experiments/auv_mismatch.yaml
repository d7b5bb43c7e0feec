# Model mismatch (Remark 10): the plant differs from eq. (67). Model-free SADP learns from this plant's data;
# model-based SADP (mode: model_based) keeps eq. (67). benchmarks/mismatch.py sweeps the overrides and both modes.
# The problem and D_M are the defaults (the paper's; docs/design.md).
name: auv_mismatch

plant:
  overrides:               # multiplicative changes to the MJCF constants, unknown to the learner
    damping_scale: 0.7
    rudder_gain_scale: 0.7

training:
  constraint_pool: 16384
  select: model_cost       # the iterate with the lowest predicted cost from x0 (this study's setting; the paper
                           # experiments return the last, docs/experiments.md)
constraint:
  tolerance: -0.02         # margin for the learned J_c's error, as in auv_model_free.yaml
  ratchet_slack: 0.002
pim:
  max_infeasible: 20       # from the first model-free runs with the trust-region PIM, not re-measured
  cut_rounds: 2             # pieces that rise above their bound outside the bundle join it (the pool is large)
