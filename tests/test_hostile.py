"""Hostile but realistic inputs and faults (issue 24): every expected failure is one clear line (a UserError /
exit 2, a ValueError from the deployed policy), never a traceback, a silent wrong result or a user file touched."""

import pytest

from sadp_mf.config import MAX_CONFIG_BYTES, check_trainable, load_config, min_transitions
from sadp_mf.errors import UserError

from .conftest import SMOKE

# ------------------------------------------------------------------------------------------------------------
# the config boundary


@pytest.mark.parametrize(
    "override, key, what",
    [
        ("pim.delta=.inf", "pim.delta", "finite"),  # was a ZeroDivisionError
        ("problem.Q=[.inf,1]", "problem.Q.0", "finite"),
        ("problem.x0=[.inf,0]", "problem.x0.0", "finite"),  # was exit 0 with "violations": 0 beside Infinity
        ("problem.x0=[.nan,0]", "problem.x0.0", "finite"),
        ("constraint.admission=-.inf", "constraint.admission", "finite"),
        ("refine.tolerance=.nan", "refine.tolerance", "finite"),
        ("data.transitions=true", "data.transitions", "boolean"),  # was read as 1
        ("problem.gamma=true", "problem.gamma", "boolean"),  # was read as 1.0
        ("problem.Q=[true,1]", "problem.Q", "boolean"),
        ("networks.critic=[16,false]", "networks.critic", "boolean"),
        ("name=true", "name", "boolean"),
        ("training.constraint_worker=1", "training.constraint_worker", "true or false"),
        ("training.constraint_worker='yes'", "training.constraint_worker", "true or false"),
        ("seed=99999999999999999999999", "seed", "2**63"),
    ],
)
def test_non_finite_bool_and_out_of_domain_values_are_refused(override, key, what):
    with pytest.raises(UserError) as e:
        load_config(SMOKE, [override])
    msg = str(e.value)
    assert "smoke.yaml" in msg and key.split(".")[-1] in msg and what in msg and "\n" not in msg


def test_bools_and_nulls_still_load_where_they_are_meant():
    cfg = load_config(SMOKE, ["training.constraint_worker=true", "pev.n_p=null", "constraint.ratchet=false"])
    assert cfg.training.constraint_worker is True and cfg.pev.n_p is None and cfg.constraint.ratchet is False
    assert load_config(SMOKE, ["pev.eps=1e-7"]).pev.eps == 1e-7  # YAML 1.1 reads 1e-7 as text: still a number


def test_a_buffer_too_small_to_train_on_names_the_minimum():
    cfg = load_config(SMOKE, ["data.transitions=2"])
    assert min_transitions(cfg) == 10  # 2 * (2 + 1 + 1 + 1) unknowns of the linear identification
    with pytest.raises(UserError, match=r"data\.transitions: 2 transitions; a run needs at least 10"):
        check_trainable(cfg)
    check_trainable(load_config(SMOKE, ["data.transitions=10"]))


@pytest.mark.parametrize(
    "content, what",
    [
        (b"\x89HDF\r\n\x1a\n\0\0\0", "binary file"),
        ("problem:\n  gamma: 0.9 # caf\xe9\n".encode("latin-1"), "not UTF-8 text (byte 0xe9 at offset 27)"),
        (b"- 1\n- 2\n", "top level must be a mapping"),
        (b"a: " + b"[" * 5000 + b"]" * 5000 + b"\n", "nesting depth"),
        (b"a: !!python/object/apply:os.system ['echo hi']\n", "malformed YAML"),
    ],
)
def test_files_that_are_not_yaml_configs_are_refused_before_parsing(tmp_path, content, what):
    p = tmp_path / "c.yaml"
    p.write_bytes(content)
    with pytest.raises(UserError, match="c.yaml") as e:
        load_config(p)
    assert what in str(e.value)


def test_a_directory_or_a_huge_file_as_config(tmp_path):
    with pytest.raises(UserError, match="is a directory, not a config file"):
        load_config(tmp_path)
    big = tmp_path / "big.yaml"
    big.write_text("problem:\n  Q: [" + ", ".join(["0.5"] * (MAX_CONFIG_BYTES // 5)) + "]\n")
    with pytest.raises(UserError, match=f"a config is YAML text of at most {MAX_CONFIG_BYTES} bytes"):
        load_config(big)


def test_an_alias_bomb_gives_a_short_line(tmp_path):
    lines = ["a: &a [1,1,1,1,1,1,1,1,1,1]"]
    for prev, name in zip("abcdefg", "bcdefgh", strict=True):
        lines.append(f"{name}: &{name} [" + ",".join([f"*{prev}"] * 10) + "]")
    p = tmp_path / "bomb.yaml"
    p.write_text("\n".join([*lines, "problem: {Q: *h}", ""]))
    with pytest.raises(UserError) as e:
        load_config(p)
    assert len(str(e.value)) < 300
