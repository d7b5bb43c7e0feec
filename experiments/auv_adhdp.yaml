# The game-based ADHDP baseline (paper ref. [55], Fig. 3c-d): the same actor, critic, disturbance networks and PEV
# as SADP, PIM by plain gradient descent on the critic with no state constraint. The problem and D_M are the
# defaults (the paper's; the discount: docs/design.md).
name: auv_adhdp

pim:
  method: gradient         # plain gradient descent, no trust region, no state constraint
