"""sadp-mf: safe adaptive dynamic programming (SADP), model-free and model-based, on a MuJoCo AUV plant.

Sign conventions, stated once for the whole library:
  * costs are minimised: the utility U(x, u, w) = x'Qx + u'Ru - beta w'w of eq. (3) and every value built on it;
  * the disturbance maximises the same cost (a two-player zero-sum game, eqs. (4)-(6));
  * constraints are h(x) <= 0: h(x) > 0 means the state has left the safe set (eq. (7)).
"""

__version__ = "0.1.0"

__all__ = ["__version__", "load_policy"]


def load_policy(directory):
    """The deployed actor of a run directory: float array (B, 2) of [psi, r] -> (B, 1) rudder angles (rad).

    Pure numpy (no torch in the loop). See :mod:`sadp_mf.policy`.
    """
    from sadp_mf.policy import load_policy as _load  # lazily: every `import sadp_mf.X` runs this file first

    return _load(directory)
