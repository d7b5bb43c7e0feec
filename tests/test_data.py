"""D_M: collection against eq. (3) and eq. (67); the TorchRL buffer; the HDF5 file and its checks."""

import h5py
import numpy as np
import pytest
import torch

from sadp_mf.data.buffer import KEYS, load_h5, make_replay_buffer, save_h5
from sadp_mf.data.collect import collect
from sadp_mf.errors import UserError
from sadp_mf.plants.auv import make_plant
from sadp_mf.plants.auv_model import eq67


@pytest.fixture
def small(smoke_cfg):
    plant = make_plant(smoke_cfg)
    data = collect(plant, smoke_cfg.data, np.random.default_rng(0), problem=smoke_cfg.problem, transitions=1500)
    return smoke_cfg, plant, data


def test_collect_shapes_and_utility(small):
    cfg, plant, data = small
    assert data.shape == (1500,)
    assert data["x"].shape == (1500, 2) and data["u"].shape == (1500, 1) and data["w"].shape == (1500, 1)
    x, u, w = data["x"].numpy(), data["u"].numpy(), data["w"].numpy()
    U = 0.5 * x[:, 0] ** 2 + x[:, 1] ** 2 + u[:, 0] ** 2 - 0.014 * w[:, 0] ** 2  # eq. (3), written out
    np.testing.assert_allclose(data["U"].numpy(), U, rtol=1e-12)
    h = np.maximum(np.abs(data["x_next"][:, 0].numpy()), np.abs(data["x_next"][:, 1].numpy())) / 0.348 - 1
    np.testing.assert_allclose(data["h_next"].numpy(), h, rtol=1e-12)
    assert np.abs(u).max() <= 0.79 and np.abs(w).max() <= 0.05


def test_collected_transitions_agree_with_eq67(small):
    _, _, data = small
    pred = eq67(data["x"].numpy(), data["u"].numpy(), data["w"].numpy())
    err = np.abs(pred - data["x_next"].numpy())
    assert err[:, 0].max() < 5e-3 and err[:, 1].max() < 2e-3


def test_initial_states_cover_omega(small):
    cfg, _, data = small
    first_wave = min(cfg.data.parallel, -(-1500 // cfg.data.episode_steps))
    starts = data["x"].numpy()[:first_wave]  # time-major: the first rows are the episodes' first states
    assert np.abs(starts).max() <= 0.348
    assert starts[:, 0].min() < -0.25 and starts[:, 0].max() > 0.25


def test_collect_is_deterministic_for_a_seed(smoke_cfg):
    plant = make_plant(smoke_cfg)
    a = collect(plant, smoke_cfg.data, np.random.default_rng(3), problem=smoke_cfg.problem, transitions=300)
    b = collect(plant, smoke_cfg.data, np.random.default_rng(3), problem=smoke_cfg.problem, transitions=300)
    assert torch.equal(a["x_next"], b["x_next"])


def test_policy_noise_behaviour_needs_and_uses_a_policy(smoke_cfg):
    cfg = smoke_cfg.model_copy(
        update={"data": smoke_cfg.data.model_copy(update={"behaviour": "policy_noise", "noise_std": 0.0})}
    )
    plant = make_plant(cfg)
    with pytest.raises(UserError):
        collect(plant, cfg.data, np.random.default_rng(0), problem=cfg.problem, transitions=10)
    data = collect(
        plant, cfg.data, np.random.default_rng(0), problem=cfg.problem, transitions=50, policy=lambda x: -0.5 * x[:, :1]
    )
    np.testing.assert_allclose(data["u"].numpy(), -0.5 * data["x"].numpy()[:, :1])


def test_h5_roundtrip_and_attributes(small, tmp_path):
    _, _, data = small
    path = save_h5(tmp_path / "d.h5", data, attrs={"seed": 7, "config_digest": "abc", "plant_xml_digest": "def"})
    back, attrs = load_h5(path)
    for key in KEYS.all():
        assert torch.equal(back[key], data[key])
    assert attrs["seed"] == 7 and attrs["schema_version"] == 1 and "created" in attrs
    with h5py.File(path) as f:
        assert f["x"].shape == (1500, 2) and f["U"].shape == (1500,) and f["h_next"].shape == (1500,)
    assert not list(tmp_path.glob(".*tmp"))  # the temporary file was renamed away


def test_h5_refuses_overwrite_without_force(small, tmp_path):
    _, _, data = small
    save_h5(tmp_path / "d.h5", data, attrs={})
    with pytest.raises(UserError, match="--force"):
        save_h5(tmp_path / "d.h5", data, attrs={})
    save_h5(tmp_path / "d.h5", data, attrs={}, force=True)


def test_h5_truncated_or_corrupt_file_is_refused(small, tmp_path):
    _, _, data = small
    path = save_h5(tmp_path / "d.h5", data, attrs={})
    raw = path.read_bytes()
    (tmp_path / "cut.h5").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(UserError, match="cut.h5"):
        load_h5(tmp_path / "cut.h5")
    (tmp_path / "junk.h5").write_bytes(b"not an hdf5 file")
    with pytest.raises(UserError, match="junk.h5"):
        load_h5(tmp_path / "junk.h5")
    with h5py.File(path, "a") as f:
        del f["x_next"]
    with pytest.raises(UserError, match="x_next"):
        load_h5(path)


def test_h5_wrong_schema_or_shape_is_refused(small, tmp_path):
    _, _, data = small
    path = save_h5(tmp_path / "d.h5", data, attrs={})
    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = 99
    with pytest.raises(UserError, match="schema_version"):
        load_h5(path)
    path = save_h5(tmp_path / "e.h5", data, attrs={})
    with h5py.File(path, "a") as f:
        del f["U"]
        f.create_dataset("U", data=np.zeros((10,)))
    with pytest.raises(UserError, match="inconsistent"):
        load_h5(path)


def test_replay_buffer_samples_deterministically(small):
    _, _, data = small
    a = make_replay_buffer(data, batch_size=64, generator=torch.Generator().manual_seed(1)).sample()
    b = make_replay_buffer(data, batch_size=64, generator=torch.Generator().manual_seed(1)).sample()
    assert a["x"].shape == (64, 2)
    assert torch.equal(a["x"], b["x"])
