"""Fill the buffer D_M = {(x_t, u_t, w_t, U_t, x_{t+1}, h(x_{t+1}))} (Remark 8) from many initial states in Omega.

Many plant instances are stepped together (one batched MuJoCo rollout per control step); each episode starts
from a state drawn uniformly in Omega and lasts ``data.episode_steps`` control steps.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
import torch
from tensordict import TensorDict
from tqdm import tqdm

from sadp_mf.config import DataConfig, ProblemConfig
from sadp_mf.data.disturbance import PolicyFn, make_process
from sadp_mf.errors import UserError
from sadp_mf.plants.base import Plant
from sadp_mf.problem import make_utility, sample_omega


def behaviour_policy(
    data: DataConfig, input_bound: Sequence[float], policy: PolicyFn | None
) -> Callable[[np.ndarray, np.random.Generator], np.ndarray]:
    """u = behaviour(x, rng), x (B, n) -> u (B, m) in rad: uniform in the input box |u_p| <= input_bound[p] (m,),
    or policy(x) plus Gaussian noise of ``data.noise_std`` clipped to the box, as ``data.behaviour`` says."""
    bound = np.asarray(input_bound)
    if data.behaviour == "uniform":
        return lambda x, rng: rng.uniform(-bound, bound, size=(x.shape[0], len(bound)))
    if policy is None:
        raise UserError("data.behaviour: 'policy_noise' needs a policy to add noise to (none is available here)")
    std = data.noise_std
    return lambda x, rng: np.clip(
        np.asarray(policy(x)).reshape(x.shape[0], -1) + rng.normal(0.0, std, size=(x.shape[0], len(bound))),
        -bound,
        bound,
    )


def collect(
    plant: Plant,
    data: DataConfig,
    rng: np.random.Generator,
    *,
    problem: ProblemConfig,
    transitions: int | None = None,
    policy: PolicyFn | None = None,
    disturbance_policy: PolicyFn | None = None,
    progress: bool = False,
) -> TensorDict:
    """Collect M transitions on the plant.

    Args:
        plant: the (unknown to the learner) plant.
        data: ``data``: M, episode length, parallelism, behaviour and disturbance.
        rng: the generator of initial states, actions and disturbances.
        problem: ``problem``: the utility eq. (3), the input bound and Omega of the initial states.
        transitions: M, overriding ``data.transitions``.
        policy: x (B, n) -> u (B, m), for the behaviour 'policy_noise'.
        disturbance_policy: x -> w, for the disturbance kind 'policy'.

    Returns:
        TensorDict of batch size (M,) with float64 entries x (M, n), u (M, m), w (M, k), U (M,),
        x_next (M, n), h_next (M,).
    """
    M = data.transitions if transitions is None else transitions
    if M < 1:
        raise UserError(f"--transitions {M}: must be >= 1")
    L = data.episode_steps
    utility = make_utility(problem)
    act = behaviour_policy(data, problem.input_bound, policy)
    dist = make_process(data.disturbance, disturbance_policy)
    n_episodes = -(-M // L)
    chunks: dict[str, list[np.ndarray]] = {k: [] for k in ("x", "u", "w", "U", "x_next", "h_next")}
    done = 0
    bar = tqdm(total=M, desc="collect", unit="tr", disable=not progress, leave=False)
    while done < n_episodes:
        n = min(data.parallel, n_episodes - done)
        x = plant.reset(sample_omega(problem, n, rng))
        for _ in range(L):
            u = act(x, rng)
            w = dist(x, rng)
            x_next = plant.step(u, w)
            chunks["x"].append(x)
            chunks["u"].append(u)
            chunks["w"].append(w)
            chunks["U"].append(utility(x, u, w))  # eq. (3)
            chunks["x_next"].append(x_next)
            chunks["h_next"].append(plant.h(x_next))
            bar.update(n)
            x = x_next
        done += n
    bar.close()
    tensors = {k: torch.from_numpy(np.concatenate(v, axis=0)[:M].astype(np.float64)) for k, v in chunks.items()}
    return TensorDict(tensors, batch_size=[M])
