"""Config: defaults, validation messages that name file and key, overrides, malformed YAML."""

import pytest
from pydantic import ValidationError

from sadp_mf.config import Config, load_config
from sadp_mf.errors import UserError

from .conftest import ROOT, SMOKE


def _write(tmp_path, text):
    p = tmp_path / "c.yaml"
    p.write_text(text)
    return p


def test_paper_experiments_load():
    for name in ("auv_model_free", "auv_model_based", "smoke"):
        cfg = load_config(ROOT / "experiments" / f"{name}.yaml")
        assert cfg.problem.Q == [0.5, 1.0] and cfg.problem.R == [1.0] and cfg.problem.beta == 0.014
        assert cfg.problem.gamma == 0.95 and cfg.problem.x0 == [0.3, -0.3]
    assert load_config(ROOT / "experiments" / "auv_model_based.yaml").mode == "model_based"
    assert load_config(ROOT / "experiments" / "auv_model_free.yaml").data.transitions == 100_000


def test_unknown_key_names_file_and_key(tmp_path):
    p = _write(tmp_path, "problem:\n  gama: 0.9\n")
    with pytest.raises(UserError, match=r"c\.yaml: unknown key 'problem\.gama'"):
        load_config(p)


@pytest.mark.parametrize(
    "text, key",
    [
        ("problem:\n  gamma: 1.5\n", "problem.gamma"),
        ("problem:\n  gamma: 0\n", "problem.gamma"),
        ("problem:\n  beta: -1\n", "problem.beta"),
        ("problem:\n  omega_max: 0\n", "problem.omega_max"),
        ("data:\n  transitions: many\n", "data.transitions"),
        ("mode: magic\n", "mode"),
        ("problem:\n  x0: [0.1]\n", "x0"),
        ("constraint:\n  tolerance: 0.0\n  admission: -0.1\n", "admission -0.1 must be >= tolerance"),
        ("constraint:\n  admission: 0.1\n  ratchet: false\n", "needs ratchet: true"),
    ],
)
def test_bad_values_are_refused_with_the_key(tmp_path, text, key):
    with pytest.raises(UserError, match=key.replace(".", r"\.")):
        load_config(_write(tmp_path, text))


def test_malformed_yaml_reports_line_and_column(tmp_path):
    p = _write(tmp_path, "problem:\n  gamma: [0.9\n  beta: 1\n")
    with pytest.raises(UserError, match=r"line \d+, column \d+"):
        load_config(p)


def test_missing_file_and_missing_buffer(tmp_path):
    with pytest.raises(UserError, match="not found"):
        load_config(tmp_path / "nope.yaml")
    with pytest.raises(UserError, match="data.buffer"):
        load_config(_write(tmp_path, "data:\n  buffer: /no/such/file.h5\n"))


def test_set_overrides(tmp_path):
    p = _write(tmp_path, "name: x\n")
    cfg = load_config(p, ["problem.gamma=0.9", "data.transitions=10", "problem.Q=[1, 2]"])
    assert cfg.problem.gamma == 0.9 and cfg.data.transitions == 10 and cfg.problem.Q == [1.0, 2.0]
    with pytest.raises(UserError, match="unknown key 'gama'"):
        load_config(p, ["problem.gama=0.9"])
    with pytest.raises(UserError, match="key=value"):
        load_config(p, ["problem.gamma"])
    with pytest.raises(UserError, match="problem.gamma"):
        load_config(p, ["problem.gamma=2"])


def test_config_is_frozen():
    cfg = Config()
    with pytest.raises(ValidationError):
        cfg.seed = 3


def test_digest_ignores_only_the_result_neutral_keys():
    from sadp_mf.config import config_digest

    base = config_digest(load_config(SMOKE))
    assert config_digest(load_config(SMOKE, ["training.constraint_worker=true"])) == base  # bit-identical runs
    assert config_digest(load_config(SMOKE, ["training.threads=2"])) != base
    assert config_digest(load_config(SMOKE, ["constraint.minibatch=64"])) != base
