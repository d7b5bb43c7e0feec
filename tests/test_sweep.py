"""sadp-mf sweep without Ray: --seeds and --grid, the plan and its data groups, the bootstrap aggregate on known
numbers, the sweep directory's checks and the user's mistakes (one line, exit 2)."""

import json
import sys
import types

import numpy as np
import pytest

from sadp_mf.aggregate import METRIC_KEYS, aggregate, interval, markdown, record, write_report
from sadp_mf.errors import UserError
from sadp_mf.sweep import check_address, prepare_dir, read_records, report
from sadp_mf.sweep_plan import PLAN_FILE, Plan, build_plan, parse_grid, parse_seeds, read_plan, write_plan

from .conftest import SMOKE, cli_main


def _main(capsys, *args):
    code, _, err = cli_main(capsys, *args)
    return code, err


@pytest.mark.parametrize(
    ("text", "seeds"),
    [("0-9", list(range(10))), ("0,2,5", [0, 2, 5]), ("0-3,7", [0, 1, 2, 3, 7]), (" 4 ", [4]), ("5-5", [5])],
)
def test_seeds_are_ranges_and_lists(text, seeds):
    assert parse_seeds(text) == seeds


@pytest.mark.parametrize(
    ("text", "says"),
    [
        ("", "is not a seed"),
        ("a", "'a' is not a seed"),
        ("-1", "'-1' is not a seed"),
        ("1.5", "'1.5' is not a seed"),
        ("3-1", "goes down; write it as 1-3"),
        ("0-2,2", "seed 2 given twice"),
        ("0-20000", "more than 10000 seeds"),
        ("0,,1", "'' is not a seed"),
    ],
)
def test_bad_seeds_say_what_is_allowed(text, says):
    with pytest.raises(UserError, match="--seeds") as e:
        parse_seeds(text)
    assert says in str(e.value)


def test_grid_values_are_yaml_and_lists_keep_their_commas():
    grid = parse_grid(["pev.max_iters=2,3", "problem.Q=[1, 2],[3,4]", "data.behaviour=uniform"])
    assert grid == [("pev.max_iters", [2, 3]), ("problem.Q", [[1, 2], [3, 4]]), ("data.behaviour", ["uniform"])]


@pytest.mark.parametrize(
    ("items", "says"),
    [
        (["pev.max_iters"], "expected key=v1,v2"),
        (["=1,2"], "expected key=v1,v2"),
        (["seed=1,2"], "the seeds are --seeds"),
        (["pev.lr=0.1", "pev.lr=0.2"], "given twice"),
        (["pev.lr=0.1,0.1"], "value '0.1' given twice"),
        (["pev.lr=0.1,"], "an empty value"),
        (["pev.lr=[1,"], "not a YAML scalar or list"),
    ],
)
def test_bad_grid_items_are_refused(items, says):
    with pytest.raises(UserError, match="--grid") as e:
        parse_grid(items)
    assert says in str(e.value)


def test_grid_keys_and_values_are_checked_by_the_config_loader():
    with pytest.raises(UserError) as e:
        build_plan([SMOKE], [0], parse_grid(["pev.foo=1"]))
    assert str(e.value).startswith("--grid pev.foo=1: ") and "allowed here: " in str(e.value)
    with pytest.raises(UserError) as e:
        build_plan([SMOKE], [0], parse_grid(["pev.max_iters=2,0"]))
    assert str(e.value).startswith("--grid pev.max_iters=0: ") and "greater than or equal to 1" in str(e.value)
    with pytest.raises(UserError, match="config file not found"):
        build_plan([SMOKE.parent / "missing.yaml"], [0], [])


def test_two_configs_of_one_name_are_refused(tmp_path):
    (tmp_path / "smoke.yaml").write_text(SMOKE.read_text())
    with pytest.raises(UserError, match="two configs named 'smoke'"):
        build_plan([SMOKE, tmp_path / "smoke.yaml"], [0], [])


def test_trials_are_settings_times_seeds_and_share_d_m_per_data_config():
    plan = build_plan([SMOKE], [0, 1, 2], parse_grid(["pev.max_iters=2,3"]), ["training.pi_iterations=2"])
    ids = [t.id for t in plan.trials]
    assert len(ids) == len(set(ids)) == 6 and "smoke-pev.max_iters=2-s1" in ids
    assert [t.resolved["seed"] for t in plan.trials[:3]] == [0, 1, 2]
    assert {t.resolved["training"]["pi_iterations"] for t in plan.trials} == {2}
    assert len(plan.data_groups()) == 1  # the seeds and the PEV grid share one D_M
    assert {t.setting.data_key for t in plan.trials} == set(plan.data_groups())
    split = build_plan([SMOKE], [0, 1], parse_grid(["data.transitions=1000,2000"]))
    assert len(split.data_groups()) == 2  # another buffer size is another D_M


def test_a_config_with_its_own_buffer_collects_nothing(tmp_path):
    buffer = tmp_path / "d.h5"
    buffer.write_bytes(b"")
    plan = build_plan([SMOKE], [0], [], [f"data.buffer={buffer}"])
    assert plan.data_groups() == {} and plan.trials[0].setting.data_key is None


def test_the_plan_survives_its_file_and_resume_names_what_differs(tmp_path):
    def plan_of(seeds, sets=None, states=8):
        return build_plan([SMOKE], seeds, parse_grid(["pev.max_iters=2,3"]), sets, verify_states=states)

    plan = plan_of([0, 1])
    write_plan(plan, tmp_path)
    again = read_plan(tmp_path)
    assert again == plan and again.difference(plan) is None
    assert plan.difference(plan_of([0, 1, 2])) == "seeds 0,1,2 instead of 0,1"
    assert "--verify-states 9 " in plan.difference(plan_of([0, 1], states=9))
    assert plan.difference(plan_of([0, 1], ["pev.lr=0.5"])).startswith("the config of smoke pev.max_iters=2")


# ------------------------------------------------------------------------------------------------------------
# the aggregate


def test_interval_on_known_numbers():
    two = interval([1.0, 3.0])  # the mean of a resample of two values is 1, 2 or 3: the 95 % interval is [1, 3]
    assert (two["n"], two["mean"], two["low"], two["high"]) == (2, 2.0, 1.0, 3.0)
    same = interval([0.5, 0.5, 0.5])
    assert (same["low"], same["high"], same["method"]) == (0.5, 0.5, "all seeds equal")
    one = interval([4.0, None])
    assert (one["n"], one["mean"], one["low"], one["high"]) == (1, 4.0, None, None)
    assert interval([])["mean"] is None
    x = np.random.default_rng(1).normal(10.0, 2.0, size=400)  # many seeds: close to mean +- 1.96 sd / sqrt(n)
    many = interval(list(x))
    half = 1.96 * x.std(ddof=1) / np.sqrt(x.size)
    assert many["low"] == pytest.approx(x.mean() - half, abs=0.1 * half)
    assert many["high"] == pytest.approx(x.mean() + half, abs=0.1 * half)
    assert interval(list(x)) == many  # a fixed generator: the same seeds give the same interval


def _summary(**kw):
    return {k: kw.get(k, 1.0) for k in METRIC_KEYS}


def test_aggregate_counts_every_trial_and_averages_only_the_finished(tmp_path):
    plan = build_plan([SMOKE], [0, 1, 2], parse_grid(["pev.max_iters=2,3"]), verify_states=8, verify_optimality=2)
    t = plan.trials
    records = {
        t[0].id: record(t[0].id, 0, "finished", None, summary=_summary(cost_x0=2.0, gap_x0=0.1)),
        t[1].id: record(t[1].id, 1, "finished", None, summary=_summary(cost_x0=4.0, gap_x0=0.3)),
        t[2].id: record(t[2].id, 2, "diverged", "PI iteration 1: PEV residual 1e+09 above 1000"),
        t[3].id: record(t[3].id, 0, "finished", None, summary=_summary(gap_states_mean=None)),
        t[4].id: record(t[4].id, 1, "killed", "WorkerCrashedError: the worker died"),
    }
    result = aggregate(plan.to_json(), {**{x.id: None for x in t}, **records})
    assert result["counts"] == {"trials": 6, "finished": 3, "diverged": 1, "failed": 0, "killed": 1, "not run": 1}
    first, second = result["settings"]
    cost = first["metrics"]["cost_x0"]
    assert (cost["n"], cost["mean"], cost["low"], cost["high"]) == (2, 3.0, 2.0, 4.0)
    assert cost["values"] == [[0, 2.0], [1, 4.0]]
    assert first["not_finished"][0]["status"] == "diverged" and "PEV residual" in first["not_finished"][0]["reason"]
    assert second["metrics"]["gap_states_mean"]["n"] == 0  # a gap that could not be measured is no zero
    md = markdown(result)
    assert "| smoke pev.max_iters=2 | 2 of 3 | 3.000 [2.000, 4.000] | +20.0 % [+10.0, +30.0] |" in md
    assert "| smoke-pev.max_iters=2-s2 | diverged | PI iteration 1" in md and "not run" in md
    paths = write_report(result, tmp_path)
    assert json.loads(paths[0].read_text()) == result and paths[2].stat().st_size > 10_000


# ------------------------------------------------------------------------------------------------------------
# the sweep directory and the command line


def test_a_new_sweep_needs_an_empty_directory_and_touches_no_users_file(tmp_path):
    plan = build_plan([SMOKE], [0], [])
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(UserError, match="exists and is not empty; pass --resume"):
        prepare_dir(tmp_path, plan, False, print)
    with pytest.raises(UserError, match="no sweep-plan.json"):
        prepare_dir(tmp_path, plan, True, print)
    assert (tmp_path / "notes.txt").read_text() == "mine" and sorted(p.name for p in tmp_path.iterdir()) == [
        "notes.txt"
    ]
    fresh = tmp_path / "sweep"
    prepare_dir(fresh, plan, False, print)
    assert (fresh / PLAN_FILE).is_file() and read_records(fresh, plan) == {plan.trials[0].id: None}
    (fresh / "sweep.md").write_text("a user's notes")
    (fresh / ".sadp-mf-manifest.json").unlink()  # sweep.md is then not the sweep's own
    with pytest.raises(UserError, match="sweep.md not written by sadp-mf"):
        report(fresh)
    assert (fresh / "sweep.md").read_text() == "a user's notes"


def test_address_and_cpus_are_checked():
    check_address(None, 2)
    check_address("auto", None)
    check_address("ray://10.0.0.1:10001", None)
    with pytest.raises(UserError, match="expected auto, ray://HOST:PORT"):
        check_address("ray:/x", None)
    with pytest.raises(UserError, match="--cpus sizes a local Ray only"):
        check_address("auto", 2)


def test_without_ray_the_sweep_says_how_to_install_it(monkeypatch):
    from sadp_mf import sweep

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError
    with pytest.raises(UserError, match=r"pip install -e '\.\[sweep\]'"):
        sweep._connect(None, 1)


def test_the_default_is_a_new_local_ray_and_a_cluster_is_joined(monkeypatch):
    from sadp_mf import sweep

    calls = []

    def init(**kw):
        calls.append(kw)
        if kw["address"] == "ray://nowhere:1":
            raise ConnectionError("could not reach nowhere:1\nmore")

    fake = types.SimpleNamespace(is_initialized=lambda: False, init=init, shutdown=lambda: None)
    monkeypatch.setitem(sys.modules, "ray", fake)
    assert sweep._connect(None, 2) == (fake, True)
    assert calls[-1]["address"] == "local" and calls[-1]["num_cpus"] == 2  # never someone else's cluster
    sweep._connect("auto", None)
    assert calls[-1]["address"] == "auto" and "num_cpus" not in calls[-1]
    with pytest.raises(UserError, match=r"^--address ray://nowhere:1: could not start or connect \(could not reach"):
        sweep._connect("ray://nowhere:1", None)


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (["--seeds", "0-x"], "--seeds '0-x': '0-x' is not a seed or a range; expected integers >= 0"),
        (["--seeds", "0-1", "--grid", "pev.nope=1,2"], "--grid pev.nope=1: pev.nope: unknown key 'nope'"),
        (["--seeds", "0-1", "--grid", "pim.delta=-1"], "--grid pim.delta=-1: "),
        ([], "--seeds: required"),
        (["--seeds", "0", "--address", "nowhere"], "--address 'nowhere': expected auto"),
        (["--seeds", "0", "--cpus-per-trial", "0"], "--cpus-per-trial 0: must be > 0"),
        (["--seeds", "0", "--verify-states", "0"], "--verify-states 0: must be >= 1"),
    ],
)
def test_user_mistakes_are_one_line_and_exit_2(capsys, tmp_path, args, says):
    code, err = _main(capsys, "sweep", SMOKE, "--out", tmp_path / "s", *args)
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1 and lines[0].startswith(f"sadp-mf: error: {says}"), err
    assert not (tmp_path / "s").exists()  # refused before anything was written


def test_command_line_mistakes_about_the_directories(capsys, tmp_path):
    code, err = _main(capsys, "sweep", tmp_path / "missing.yaml", "--seeds", "0", "--out", tmp_path / "s")
    assert code == 2 and "missing.yaml: config file not found" in err
    code, err = _main(capsys, "sweep", "--report", tmp_path)
    assert code == 2 and "no sweep-plan.json (not a sweep directory" in err
    code, err = _main(capsys, "sweep", "--report", tmp_path, "--seeds", "0")
    assert code == 2 and "drop --seeds" in err
    code, err = _main(capsys, "sweep", SMOKE, "--seeds", "0")
    assert code == 2 and "--out DIR: required" in err
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("")
    code, err = _main(capsys, "sweep", SMOKE, "--seeds", "0", "--out", tmp_path / "full")
    assert code == 2 and "exists and is not empty" in err and len(err.strip().splitlines()) == 1


def test_plan_file_must_be_a_plan(tmp_path):
    (tmp_path / PLAN_FILE).write_text("[1, 2]")
    with pytest.raises(UserError, match="not a sweep plan"):
        read_plan(tmp_path)
    (tmp_path / PLAN_FILE).write_text('{"format": "other"}')
    with pytest.raises(UserError, match="not a sweep plan of sadp-mf"):
        Plan.from_json(json.loads((tmp_path / PLAN_FILE).read_text()), "x")


@pytest.mark.slow  # trains a smoke run until it diverges
def test_a_diverging_trial_is_recorded_with_its_reason(tmp_path):
    from sadp_mf.trial import run_trial

    (trial,) = build_plan([SMOKE], [0], parse_grid(["pev.max_residual=1e-12"])).trials
    rec = run_trial(trial.id, trial.resolved, tmp_path / trial.id, verify_states=8, verify_optimality=0)
    assert rec["status"] == "diverged" and rec["reason"].startswith("PI iteration 1: PEV residual")
    assert rec["summary"] == {} and rec["id"] == trial.id and rec["seed"] == 0
    assert f"diverged: {rec['reason']}" in (tmp_path / trial.id / "trial.log").read_text()
    assert (tmp_path / trial.id / "run" / "checkpoint.pt").is_file()  # the last good checkpoint kept
