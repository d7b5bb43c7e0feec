"""The model-free run with the PIM's J_c by differentiable rollouts of the new policy through the learned model.

    python benchmarks/rollout_constraint.py run experiments/auv_model_free.yaml --out DIR [--seed S] [--set K=V ...]

These are `sadp-mf run`'s arguments. It measures an upper bound, and it is not a mode of the library. The mission's
model-free PIM reads the J_c network, whose one-step constraint Q_c^{u_i}(x, u(x)) does not see the new policy act
at the states it passes. Here each constraint state's J_c is the max over the adversaries of N_c-step rollouts of
the candidate policy through the learned ensemble's mean. That is the model-based mode's constraint
(``SADP._model_safe_cost``) with the learned model in place of eq. (67). The J_c network is still fitted, and
the PIM does not read it. So the run shows what the rest of the model-free pipeline is worth (the critic from
the learned model, the same PIM) when the constraint sees the continuation: docs/experiments.md, "The model-free
Lagrangian's constraint". Then judge it with `sadp-mf verify DIR --optimality 200`.
"""

from __future__ import annotations

import sys

from sadp_mf.sadp import algorithm

# J_c(x) of the policy by rollouts through the learner's model (the learned ensemble's mean here), as the
# model-based mode reads it; in this process only (the J_c worker only fits the network)
algorithm.SADP.safe_cost_now = algorithm.SADP._model_safe_cost

if __name__ == "__main__":  # the J_c worker process imports this module again (spawn): it must not start a run
    from sadp_mf.cli import main

    if sys.argv[1:2] != ["run"]:
        sys.exit("usage: python benchmarks/rollout_constraint.py run CONFIG --out DIR [sadp-mf run's options]")
    sys.argv = ["sadp-mf", *sys.argv[1:]]
    main()
