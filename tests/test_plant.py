"""The MJCF plant against the ODE (66) and the discrete model (67); the dm_control and TorchRL faces."""

import numpy as np
import pytest
import torch
from scipy.integrate import solve_ivp

from sadp_mf.config import Config
from sadp_mf.plants.auv import make_plant
from sadp_mf.plants.auv_model import eq67, linearisation

# eq. (66) with Table 1, written out independently of the XML
I_TOTAL = 11.61 + 53.87


def ode66(t, s, u, w):
    psi, r = s
    return [r, (-13.66 * r - 10.37 * r * abs(r) + 7.103 * u + 4.58 * w) / I_TOTAL]


def _samples(rng, n):
    x = rng.uniform(-0.348, 0.348, (n, 2))
    u = rng.uniform(-0.79, 0.79, (n, 1))
    w = rng.uniform(-0.05, 0.05, (n, 1))
    return x, u, w


def test_one_step_matches_ode66(rng):
    x, u, w = _samples(rng, 150)
    plant = make_plant(Config(), threads=1)
    got = plant.transition(x, u, w)
    ref = np.array(
        [
            solve_ivp(ode66, (0, 0.2), x[i], args=(u[i, 0], w[i, 0]), rtol=1e-10, atol=1e-12).y[:, -1]
            for i in range(len(x))
        ]
    )
    np.testing.assert_allclose(got, ref, atol=1e-4, rtol=0)


def test_one_step_matches_eq67_within_euler_error(rng):
    x, u, w = _samples(rng, 2000)
    plant = make_plant(Config(), threads=2)
    err = np.abs(plant.transition(x, u, w) - eq67(x, u, w))
    plant.close()
    assert err[:, 0].max() < 5e-3
    assert err[:, 1].max() < 2e-3
    assert err[:, 0].max() > 1e-4  # the Euler discretisation error is real: the plant is not eq. (67)


def test_batched_step_equals_one_by_one(rng):
    x, u, w = _samples(rng, 20)
    plant = make_plant(Config(), threads=2)
    batched = plant.transition(x, u, w)
    single = np.concatenate([plant.transition(x[i : i + 1], u[i : i + 1], w[i : i + 1]) for i in range(20)])
    plant.close()
    np.testing.assert_allclose(batched, single, atol=1e-14)


def test_serial_steps_give_the_pooled_steps_bit_for_bit(rng):
    # the Monte-Carlo-return mode runs its value episodes on one thread beside the J_c worker (plant.serial()),
    # through the plant's meter; they must be the pooled ones, and the pool must be back after the block
    from sadp_mf.plants.meter import PlantMeter

    x, u, w = _samples(rng, 64)
    plant = PlantMeter(make_plant(Config(), threads=2))
    pooled = plant.transition(x, u, w)
    with plant.serial():
        assert plant.plant._serial
        serial = plant.transition(x, u, w)
    assert not plant.plant._serial
    plant.close()
    np.testing.assert_array_equal(serial, pooled)
    assert plant.count("rollouts")["transitions"] == 128  # both booked


def test_rudder_is_clamped_by_ctrlrange():
    plant = make_plant(Config(), threads=1)
    x = np.zeros((1, 2))
    a = plant.transition(x, np.array([[0.79]]), np.zeros((1, 1)))
    b = plant.transition(x, np.array([[5.0]]), np.zeros((1, 1)))
    np.testing.assert_allclose(a, b)


def test_overrides_change_the_plant():
    x, u, w = np.array([[0.1, 0.2]]), np.array([[0.3]]), np.zeros((1, 1))
    base = make_plant(Config(), threads=1).transition(x, u, w)
    cfg = Config.model_validate({"plant": {"overrides": {"damping_scale": 1.3}}})
    damped = make_plant(cfg, threads=1).transition(x, u, w)
    assert damped[0, 1] < base[0, 1] - 1e-3


def test_eq67_torch_numpy_and_gradient():
    x = torch.tensor([[0.3, -0.3], [0.0, 0.1]], dtype=torch.float64)
    u = torch.tensor([[0.2], [-0.5]], dtype=torch.float64, requires_grad=True)
    w = torch.zeros(2, 1, dtype=torch.float64)
    xt = eq67(x, u, w)
    xn = eq67(x.numpy(), u.detach().numpy(), w.numpy())
    np.testing.assert_allclose(xt.detach().numpy(), xn, atol=1e-15)
    xt[:, 1].sum().backward()
    np.testing.assert_allclose(u.grad.numpy(), 0.0216)
    A, B, E = linearisation()
    np.testing.assert_allclose(
        A @ [0.01, 0.02] + B[:, 0] * 0.1,
        eq67(np.array([0.01, 0.02]), np.array([0.1]), np.array([0.0])),
        atol=2e-5,
    )


def test_dm_control_env_reads_state_by_name_and_rewards_minus_utility(rng):
    from sadp_mf.plants.auv_env import make_env

    env = make_env(Config(), rng=rng, time_limit_steps=3, x0=[0.3, -0.3])
    ts = env.reset()
    np.testing.assert_allclose(ts.observation["x"], [0.3, -0.3])
    assert env.physics.yaw() == pytest.approx(0.3)
    ts = env.step(np.array([0.1]))
    assert ts.reward == pytest.approx(-(0.5 * 0.09 + 0.09 + 0.01))
    plant = make_plant(Config(), threads=1)
    np.testing.assert_allclose(
        ts.observation["x"], plant.transition(np.array([[0.3, -0.3]]), [[0.1]], [[0.0]])[0], atol=1e-12
    )
    env.step(np.array([0.0]))
    ts = env.step(np.array([0.0]))
    assert ts.last()


def test_dm_control_disturbance_input_moves_the_hull(rng):
    from sadp_mf.plants.auv_env import make_env

    env = make_env(Config(), rng=rng, time_limit_steps=2, x0=[0.0, 0.0])
    env.reset()
    env.task.set_disturbance(0.05)
    ts = env.step(np.array([0.0]))
    assert ts.observation["x"][1] == pytest.approx(0.05 * 4.58 * 0.2 / I_TOTAL, rel=0.05)


def test_torchrl_wrapper_rollout(rng):
    from sadp_mf.plants.auv_env import make_torchrl_env

    env = make_torchrl_env(Config(), rng=rng, time_limit_steps=4)
    td = env.rollout(4)
    assert td["next", "x"].shape == (4, 2)
    assert td["action"].abs().max() <= 0.79 + 1e-12


def test_assets_and_experiments_ship_as_package_data():
    # the top-level assets/ and experiments/ are the data packages sadp_mf.assets and sadp_mf.experiments
    # (pyproject.toml), so the plant and `sadp-mf bench` find them in a non-editable install too
    from importlib import resources

    from sadp_mf.plants.auv import default_xml

    assert default_xml().is_file() and default_xml().name == "auv_yaw.xml"
    names = {p.name for p in resources.files("sadp_mf.experiments").iterdir()}
    assert {"auv_model_based.yaml", "auv_model_free.yaml", "smoke.yaml"} <= names
