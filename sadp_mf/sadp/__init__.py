"""SADP (Algorithm 1): rollouts and targets, policy evaluation, the constrained trust-region PIM, the PI loop."""
