"""The ``sadp-mf`` command line: the only place that seeds globals and prints.

A user mistake (bad config, missing file, existing output) prints one line ``sadp-mf: error: ...`` and exits 2.
"""

from __future__ import annotations

import json
import shlex
import signal
import sys
import time
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from sadp_mf.errors import DivergenceError, Terminated, UserError

try:  # the click exception types typer uses (typer >= 0.25 vendors click as typer._click)
    from typer._click import exceptions as _click
except ImportError:  # pragma: no cover - older typer
    from click import exceptions as _click

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Safe adaptive dynamic programming (SADP) on a MuJoCo AUV: collect, train, compare, verify.",
)

# what an interrupted command tells the user (set by the command once it knows its output)
_on_interrupt: dict = {"hint": "", "signal": None}

SetOpt = Annotated[list[str] | None, typer.Option("--set", help="override a config key: --set problem.gamma=0.9")]


def _load(config: Path, seed: int | None, sets: list[str] | None):
    from sadp_mf.config import load_config  # each command imports what it runs: --help and mistakes stay fast

    overrides = list(sets or [])
    if seed is not None:
        if seed < 0:
            raise UserError(f"--seed {seed}: must be >= 0")
        overrides.append(f"seed={seed}")
    return load_config(config, overrides)


@app.command()
def collect(
    config: Annotated[Path, typer.Argument(help="experiment YAML")],
    out: Annotated[Path, typer.Option("--out", help="HDF5 file to write")],
    transitions: Annotated[int | None, typer.Option(help="number M of transitions (default: data.transitions)")] = None,
    seed: Annotated[int | None, typer.Option(help="seed (default: the config's)")] = None,
    force: Annotated[bool, typer.Option("--force", help="overwrite an existing file")] = False,
    sets: SetOpt = None,
) -> None:
    """Collect the buffer D_M on the MuJoCo plant and save it as HDF5."""
    from sadp_mf.config import config_digest, config_to_dict, write_resolved  # pydantic and YAML, not for --help
    from sadp_mf.outputs import check_writable_dir

    if transitions is not None and transitions < 1:
        raise UserError(f"--transitions {transitions}: must be >= 1")
    cfg = _load(config, seed, sets)
    if transitions is not None:
        cfg = cfg.model_copy(update={"data": cfg.data.model_copy(update={"transitions": transitions})})
    if out.is_dir():
        raise UserError(f"--out {out}: is a directory; give a file name such as {out}/buffer.h5")
    sidecar = out.parent / f"{out.stem}.config.yaml"
    for target, what in ((out, "the buffer"), (sidecar, "its resolved-config sidecar")):
        if target.exists() and target.resolve() == config.resolve():  # never overwrite the input, --force or not
            raise UserError(f"--out {out}: {what} {target} is the input config {config}; choose another --out name")
    if out.exists() and not force:
        raise UserError(f"{out}: file exists; pass --force to overwrite it")
    if sidecar.exists() and not force:
        raise UserError(f"{sidecar}: exists (the resolved-config sidecar of --out {out}); pass --force to overwrite it")
    check_writable_dir(out.parent, f"--out {out}")  # before the collection, not after it
    _on_interrupt["hint"] = f"nothing was written to {out} (it is written whole at the end)"
    from sadp_mf.data.buffer import save_h5  # torch and MuJoCo only once the arguments are known to be right
    from sadp_mf.data.collect import collect as run_collect
    from sadp_mf.plants.auv import make_plant

    plant = make_plant(cfg)
    t0 = time.perf_counter()
    data = run_collect(
        plant, cfg.data, np.random.default_rng(cfg.seed), problem=cfg.problem, progress=sys.stderr.isatty()
    )
    seconds = time.perf_counter() - t0
    plant.close()
    attrs = {
        "config_digest": config_digest(cfg),
        "plant_xml_digest": plant.xml_digest,
        "seed": cfg.seed,
        "config": json.dumps(config_to_dict(cfg)),
    }
    save_h5(out, data, attrs=attrs, force=force)
    write_resolved(cfg, out.parent, f"{out.stem}.config.yaml")
    typer.echo(f"wrote {data.shape[0]} transitions to {out} in {seconds:.2f} s")


@app.command()
def run(
    config: Annotated[Path, typer.Argument(help="experiment YAML")],
    out: Annotated[Path, typer.Option("--out", help="run directory")],
    seed: Annotated[int | None, typer.Option(help="seed (default: the config's)")] = None,
    force: Annotated[bool, typer.Option("--force", help="overwrite a non-empty run directory")] = False,
    resume: Annotated[bool, typer.Option("--resume", help="continue a stopped run from DIR/checkpoint.pt")] = False,
    sets: SetOpt = None,
) -> None:
    """Collect (or reuse) D_M, train SADP, evaluate 300 steps from x0 on the MuJoCo plant; write DIR."""
    if force and resume:
        raise UserError("--force and --resume exclude each other")
    cfg = _load(config, seed, sets)  # before importing torch and MuJoCo: a user mistake is told in a second
    from sadp_mf.run import run_experiment

    again = ["sadp-mf", "run", str(config), "--out", str(out)]
    again += [*(["--seed", str(seed)] if seed is not None else []), *(a for s in sets or [] for a in ("--set", s))]
    _on_interrupt["hint"] = f"the run can be resumed with: {shlex.join([*again, '--resume'])}"
    result = run_experiment(
        cfg,
        out,
        force=force,
        resume=resume,
        progress=sys.stderr.isatty(),
        config_path=config,
        notify=lambda msg: typer.echo(f"sadp-mf: {msg}", err=True),
    )
    keys = (
        "mode",
        "closed_loop_discounted",
        "violations",
        "max_abs_psi",
        "final_state",
        "pi_iterations",
        "seconds_per_pi_iteration",
        "train_seconds",
    )
    typer.echo(json.dumps({k: result[k] for k in keys}))
    typer.echo(f"wrote {out}/metrics.json, policy.safetensors, log.csv, trajectory.png, cost_to_go.png")


@app.command()
def check(
    config: Annotated[Path, typer.Argument(help="experiment YAML")],
    seed: Annotated[int | None, typer.Option(help="seed (default: the config's)")] = None,
    sets: SetOpt = None,
) -> None:
    """Validate a config and its --set values as `run` would, without running anything; print its digest."""
    from sadp_mf.config import check_trainable, config_digest  # pydantic and YAML, not for --help

    cfg = _load(config, seed, sets)
    if cfg.data.buffer is None:
        check_trainable(cfg, source=f"{config}: data.transitions")
    typer.echo(f"{config}: valid ({cfg.mode}, {cfg.data.transitions} transitions); digest {config_digest(cfg)[:16]}")


@app.command()
def info(
    file: Annotated[Path, typer.Argument(help="HDF5 buffer")],
    as_json: Annotated[bool, typer.Option("--json", help="print JSON instead of text")] = False,
) -> None:
    """Print a summary of a buffer file: count, per-column ranges, attributes."""
    from sadp_mf.data.buffer import load_h5, summary  # h5py and torch, not for --help

    data, attrs = load_h5(file)
    s = summary(data, attrs)
    if as_json:
        typer.echo(json.dumps(s, indent=2))
        return
    typer.echo(f"file         {file}")
    typer.echo(f"transitions  {s['transitions']}")
    for key, cols in s["ranges"].items():
        typer.echo(f"{key:<12} " + "  ".join(f"[{lo:+.4f}, {hi:+.4f}]" for lo, hi in cols))
    for key, value in s["attributes"].items():
        typer.echo(f"{key:<16} {value}")


@app.command()
def bench(
    transitions: Annotated[int, typer.Option(help="transitions for the collection benchmark")] = 100_000,
    repeats: Annotated[int, typer.Option(help="repetitions; the median is reported")] = 3,
    config: Annotated[Path | None, typer.Option(help="experiment YAML (default: built-in defaults)")] = None,
    only: Annotated[
        str | None, typer.Option(help="run one benchmark: collection, latency, pi_iteration or pi_iteration_mc")
    ] = None,
    sets: SetOpt = None,
) -> None:
    """Benchmarks (printed as JSON): collection throughput, control latency at batch 1 (the deployed policy as C
    in a C loop and through ctypes, numpy, ONNX Runtime; MPC with IPOPT and with RTI), seconds per PI iteration
    model-based vs model-free and of the Monte-Carlo-return mode with and without its J_c worker (--set overrides
    their experiments' keys)."""
    from sadp_mf.bench import run_benchmarks  # config and export here; torch and MuJoCo per benchmark

    if repeats < 1 or transitions < 1:
        raise UserError(f"--repeats {repeats} / --transitions {transitions}: both must be >= 1")
    if only is not None and only not in ("collection", "latency", "pi_iteration", "pi_iteration_mc"):
        raise UserError(f"--only {only!r}: expected collection, latency, pi_iteration or pi_iteration_mc")
    typer.echo(
        json.dumps(run_benchmarks(config, transitions=transitions, repeats=repeats, only=only, sets=sets), indent=2)
    )


@app.command()
def verify(
    directory: Annotated[Path, typer.Argument(metavar="DIR", help="finished run directory")],
    states: Annotated[int, typer.Option(help="initial states N, drawn from the robust viability kernel")] = 1000,
    disturbance: Annotated[str, typer.Option(help="none | uniform:A | gauss:VAR | worst")] = "uniform:0.05",
    steps: Annotated[int, typer.Option(help="closed-loop control steps T")] = 300,
    seed: Annotated[int, typer.Option(help="seed of the initial states and the disturbance samples")] = 0,
    kernel: Annotated[
        str, typer.Option(help="plant | model: the plant's kernel, or (model-based) its intersection with eq. (67)'s")
    ] = "plant",
    optimality: Annotated[
        int, typer.Option(help="also the optimality gap over N kernel states against each one's optimum (0: off)")
    ] = 0,
    policy: Annotated[
        str | None, typer.Option(help="a policy file of DIR instead of policy.safetensors (policy_sadp.safetensors)")
    ] = None,
) -> None:
    """Monte-Carlo safety check of a run: N closed loops on the MuJoCo plant from the viability kernel; with
    --optimality, the gap to each state's own optimum too (and DIR/optimality.png); JSON."""
    from sadp_mf.verify import verify_run  # it loads torch and MuJoCo only after checking the arguments

    report = verify_run(
        directory, states, disturbance, steps, seed, kernel=kernel, optimality=optimality, policy_file=policy
    )
    typer.echo(json.dumps(report, indent=2))


@app.command()
def compare(
    configs: Annotated[list[Path], typer.Argument(metavar="CONFIG...", help="experiment YAMLs, one row each")],
    out: Annotated[Path, typer.Option("--out", help="output directory")],
    reuse: Annotated[
        list[Path] | None,
        typer.Option("--reuse", metavar="RUNDIR", help="finished run directory to reuse for the config of its name"),
    ] = None,
    force: Annotated[bool, typer.Option("--force", help="write into a non-empty output directory")] = False,
) -> None:
    """SADP, ADHDP and MPC side by side: train (or reuse) each config, evaluate, measure the control latency;
    write compare.json/.md, robustness.md, table2.md and fig3-7.png into DIR."""
    from sadp_mf.compare import run_compare  # its plan() tells a mistake before torch, MuJoCo and CasADi load

    result = run_compare(configs, out, reuse=reuse or [], force=force, progress=sys.stderr.isatty())
    typer.echo((out / "compare.md").read_text().rstrip())
    files = "compare.json, compare.md, robustness.md, table2.md, fig3-7.png"
    typer.echo(f"wrote {len(result['rows'])} rows to {out}: {files}")


@app.command()
def sweep(
    configs: Annotated[list[Path] | None, typer.Argument(metavar="CONFIG...", help="experiment YAMLs")] = None,
    seeds: Annotated[str | None, typer.Option(help="seeds of every setting: 0-9, 0,2,5 or 0-4,10")] = None,
    grid: Annotated[
        list[str] | None,
        typer.Option("--grid", metavar="KEY=V1,V2", help="a config key and its values; several --grid: their product"),
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="sweep directory")] = None,
    address: Annotated[
        str | None, typer.Option(help="a running Ray cluster: auto, ray://HOST:PORT (default: a local Ray)")
    ] = None,
    cpus: Annotated[int | None, typer.Option(help="CPUs of the local Ray (default: all of this machine's)")] = None,
    cpus_per_trial: Annotated[float, typer.Option(help="CPUs Ray reserves for each trial")] = 1.0,
    resume: Annotated[
        bool, typer.Option("--resume", help="continue a stopped sweep in --out (CONFIG... may be left out)")
    ] = False,
    verify_states: Annotated[int, typer.Option(help="verify --states of each trial: disturbed closed loops")] = 1000,
    verify_optimality: Annotated[
        int, typer.Option(help="verify --optimality of each trial: kernel states of the gap (0: none)")
    ] = 200,
    report_dir: Annotated[
        Path | None, typer.Option("--report", metavar="DIR", help="only rebuild DIR's sweep.json/.md/.png")
    ] = None,
    sets: SetOpt = None,
) -> None:
    """Many runs on Ray: every CONFIG at every --grid point and seed is a run directory (`run`, then `verify`);
    per setting the mean over seeds and a 95 % bootstrap interval in DIR/sweep.json, sweep.md, sweep.png."""
    from sadp_mf.sweep_plan import build_plan, parse_grid, parse_seeds, read_plan  # not for --help

    if report_dir is not None:
        given = [n for n, v in (("CONFIG", configs), ("--out", out), ("--seeds", seeds), ("--grid", grid)) if v]
        if given or resume:
            drop = ", ".join(given) or "--resume"
            raise UserError(f"--report DIR rebuilds a sweep's aggregate from its trials alone; drop {drop}")
        from sadp_mf.sweep import report

        report(report_dir)
        typer.echo((report_dir / "sweep.md").read_text().rstrip())
        typer.echo(f"wrote {report_dir}/sweep.json, sweep.md, sweep.png")
        return
    if out is None:
        raise UserError("--out DIR: required (the sweep directory)")
    if resume and not configs:
        if seeds or grid or sets:
            raise UserError("--resume without CONFIG... takes the sweep's own plan; drop --seeds, --grid and --set")
        plan = read_plan(out)
    else:
        if seeds is None:
            raise UserError("--seeds: required, e.g. --seeds 0-9")
        plan = build_plan(
            list(configs or []),
            parse_seeds(seeds),
            parse_grid(grid),
            sets,
            verify_states=verify_states,
            verify_optimality=verify_optimality,
        )
    from sadp_mf.sweep import check_address, run_sweep  # scipy.stats, matplotlib: once the plan is checked

    check_address(address, cpus)
    again = shlex.join(["sadp-mf", "sweep", "--out", str(out), "--resume"])
    _on_interrupt["hint"] = f"the sweep can be resumed with: {again}"
    result = run_sweep(
        plan,
        out,
        resume=resume,
        address=address,
        cpus=cpus,
        cpus_per_trial=cpus_per_trial,
        progress=sys.stderr.isatty(),
        notify=lambda msg: typer.echo(f"sadp-mf: {msg}", err=True),
    )
    typer.echo((out / "sweep.md").read_text().rstrip())
    typer.echo(f"wrote {out}/sweep.json, sweep.md, sweep.png; the trials in {out}/trials/")
    c = result["counts"]
    if c["finished"] < c["trials"]:
        typer.echo(
            f"sadp-mf: {c['trials'] - c['finished']} of {c['trials']} trials did not finish (sweep.md lists them); "
            "--resume runs the failed and killed ones again",
            err=True,
        )
        raise typer.Exit(3)


@app.command()
def export(
    directory: Annotated[Path, typer.Argument(metavar="DIR", help="finished run directory")],
    fmt: Annotated[str, typer.Option("--format", help="c (NAME.c and NAME.h, dependency-free) or onnx (NAME.onnx)")],
    out: Annotated[Path, typer.Option("--out", help="file to write: NAME.c (its header beside it) or NAME.onnx")],
    force: Annotated[bool, typer.Option("--force", help="overwrite existing output files")] = False,
) -> None:
    """Export the run's deployed policy as dependency-free C or as ONNX (checked with onnxruntime where it is
    installed); both carry the run's config digest and the policy's input/output conventions."""
    from sadp_mf.export import export_policy  # pydantic and YAML; torch only for ONNX

    summary = export_policy(directory, fmt, out, force=force)
    typer.echo(json.dumps(summary))
    typer.echo(f"wrote {', '.join(summary['files'])}")


def _click_exceptions():
    """The click exception types typer uses: its usage error and bare-command help (``()`` where missing)."""
    return getattr(_click, "ClickException", ()), getattr(_click, "NoArgsIsHelpError", ())


def _on_signal(signum, frame) -> None:
    """SIGINT and SIGTERM: remember which (typer turns the KeyboardInterrupt into a bare exit 130), then unwind."""
    _on_interrupt["signal"] = signum
    raise Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()


def _interrupted(e: BaseException | None = None) -> None:
    """One line saying what was interrupted and where to go on from, then exit 130 (Ctrl-C) or 143 (SIGTERM)."""
    term = _on_interrupt.get("signal") == signal.SIGTERM or isinstance(e, Terminated)
    name, code = ("terminated (SIGTERM)", 143) if term else ("interrupted", 130)
    hint = _on_interrupt["hint"]
    print(f"sadp-mf: {name}" + (f"; {hint}" if hint else ""), file=sys.stderr)
    sys.exit(code)


def main() -> None:
    # SIGTERM (kill, a scheduler's timeout) unwinds like Ctrl-C: atomic writes remove their temporary files,
    # the J_c worker is closed, and the user is told where the run can be resumed. The handlers are restored on
    # the way out (main may be called in a process that goes on, e.g. a test)
    _on_interrupt.update(hint="", signal=None)
    previous = {}
    for signum, default in ((signal.SIGTERM, signal.SIG_DFL), (signal.SIGINT, signal.default_int_handler)):
        if signal.getsignal(signum) is default:  # a signal the parent ignores (nohup, a background job) stays so
            previous[signum] = signal.signal(signum, _on_signal)
    try:
        _main()
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


def _main() -> None:
    usage_error, no_args = _click_exceptions()
    try:
        code = app(standalone_mode=False)
        if _on_interrupt["signal"] is not None or code == 130:  # typer's Exit(130) for a KeyboardInterrupt
            _interrupted()
    except UserError as e:
        print(f"sadp-mf: error: {e}", file=sys.stderr)
        sys.exit(2)
    except DivergenceError as e:
        print(f"sadp-mf: diverged: {e}; the last good checkpoint is kept", file=sys.stderr)
        sys.exit(3)
    except KeyboardInterrupt as e:
        _interrupted(e)
    except MemoryError:
        print("sadp-mf: error: out of memory (a size in the config too large for this machine?)", file=sys.stderr)
        sys.exit(2)
    except OSError as e:  # an I/O failure no command foresaw (full disk, a vanished file): one line, no traceback
        where = f"{e.filename}: " if e.filename else ""
        print(f"sadp-mf: error: {where}{e.strerror or e}", file=sys.stderr)
        sys.exit(2)
    except Exception as e:
        if no_args and isinstance(e, no_args):  # bare `sadp-mf`: the help text
            print(e.format_message(), file=sys.stderr)
            sys.exit(2)
        if usage_error and isinstance(e, usage_error):  # usage errors: one line, like every other user mistake
            print(f"sadp-mf: error: {e.format_message()}", file=sys.stderr)
            sys.exit(e.exit_code)
        raise
    sys.exit(code if isinstance(code, int) else 0)


if __name__ == "__main__":
    main()
