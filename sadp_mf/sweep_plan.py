"""What a sweep runs: ``--seeds`` and ``--grid`` parsed, every trial's config validated, D_M's groups, the plan file.

A sweep is configs x grid points x seeds. A *setting* is one config at one grid point (the grid's keys are config
keys, as in ``--set``); a *trial* is a setting at one seed. Every trial's config is validated here, before Ray is
started, so a user mistake is one line in a second. Trials whose plant, problem, data section and config seed
agree share one D_M (``data_key``): the buffer is collected once with the config's own ``seed`` and every seed of
the group trains on it (``data.buffer``); the seeds vary the learning, not the data.

The plan is written to DIR/sweep-plan.json; ``--resume`` refuses a sweep whose plan differs from it.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from sadp_mf.atomic import atomic_write
from sadp_mf.config import check_trainable, config_from_dict, config_to_dict, load_config
from sadp_mf.errors import UserError

PLAN_FILE = "sweep-plan.json"
PLAN_FORMAT = "sadp-mf-sweep-plan-1"
MAX_SEEDS = 10_000
SEEDS_HELP = "integers >= 0 as N, A-B or a comma list of them (0-9, 0,2,5, 0-4,10)"
_SAFE = re.compile(r"[^A-Za-z0-9._=,+-]")


def parse_seeds(text: str) -> list[int]:
    """``0-9`` -> [0, ..., 9]; ``0,2,5`` and ``0-3,7`` likewise; each seed at most once.

    Raises:
        UserError: naming the part that is not a seed or a range, a range going down, a repeated seed, or more
            than MAX_SEEDS seeds.
    """
    seeds: list[int] = []
    for part in (p.strip() for p in str(text).split(",")):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if m is None:
            raise UserError(f"--seeds {text!r}: {part!r} is not a seed or a range; expected {SEEDS_HELP}")
        lo, hi = int(m[1]), int(m[2]) if m[2] is not None else int(m[1])
        if hi < lo:
            raise UserError(f"--seeds {text!r}: the range {part!r} goes down; write it as {hi}-{lo}")
        if hi - lo + 1 + len(seeds) > MAX_SEEDS:
            raise UserError(f"--seeds {text!r}: more than {MAX_SEEDS} seeds")
        seeds.extend(range(lo, hi + 1))
    repeated = sorted({s for s in seeds if seeds.count(s) > 1})
    if repeated:
        raise UserError(f"--seeds {text!r}: seed {repeated[0]} given twice; each seed once")
    return seeds


def _split_values(text: str) -> list[str]:
    """Split on the commas outside brackets: ``1,2`` -> [1, 2]; ``[1,2],[3,4]`` -> two lists."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        depth += ch in "[{"
        depth -= ch in "]}"
        if ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return [p.strip() for p in parts]


def parse_grid(items: list[str] | None) -> list[tuple[str, list[Any]]]:
    """``["pev.max_iters=2,3", "problem.gamma=0.9,0.95"]`` -> [(key, [values as YAML scalars or lists]), ...].

    The keys are checked against the config here only for their form; ``build_plan`` validates every value.

    Raises:
        UserError: an item without ``=``, an empty key or value, ``seed`` (that is ``--seeds``), a key given
            twice, a value that is not YAML or is given twice.
    """
    grid: list[tuple[str, list[Any]]] = []
    for item in items or []:
        key, eq, raw = item.partition("=")
        key = key.strip()
        if not eq or not key:
            raise UserError(f"--grid {item!r}: expected key=v1,v2,... with a config key, e.g. --grid pev.max_iters=2,4")
        if key == "seed":
            raise UserError(f"--grid {item!r}: the seeds are --seeds (e.g. --seeds 0-9), not a grid key")
        if key in (k for k, _ in grid):
            raise UserError(f"--grid {key}: given twice; list all its values in one --grid {key}=v1,v2")
        values = []
        for text in _split_values(raw):
            if not text:
                raise UserError(f"--grid {item!r}: an empty value; expected key=v1,v2,...")
            try:
                value = yaml.safe_load(text)
            except yaml.YAMLError:
                raise UserError(f"--grid {key}={text}: {text!r} is not a YAML scalar or list") from None
            if any(json.dumps(value) == json.dumps(v) for v in values):
                raise UserError(f"--grid {key}: value {text!r} given twice")
            values.append(value)
        grid.append((key, values))
    return grid


def _override(key: str, value: Any) -> str:
    """The ``--set`` string of a grid value (JSON is YAML: lists, strings and numbers read back as they were)."""
    return f"{key}={json.dumps(value)}"


def point_label(point: dict[str, Any]) -> str:
    """``{"pev.max_iters": 2}`` -> ``pev.max_iters=2`` (the grid point as a reader types it)."""
    return ",".join(f"{k}={v if isinstance(v, str) else json.dumps(v)}" for k, v in point.items())


def _slug(text: str) -> str:
    """A directory-name form of a label: unsafe characters replaced, a hash added when anything was changed."""
    safe = _SAFE.sub("_", text)
    if safe != text or len(safe) > 80:
        safe = f"{safe[:60]}-{hashlib.sha256(text.encode()).hexdigest()[:8]}"
    return safe


def data_key(resolved: dict) -> str | None:
    """The D_M group of a trial's config: what the collection reads (plant, problem, data, the config's seed);
    None when the config names its own ``data.buffer``."""
    if resolved["data"].get("buffer") is not None:
        return None
    data = {k: v for k, v in resolved["data"].items() if k != "buffer"}
    what = {"plant": resolved["plant"], "problem": resolved["problem"], "data": data, "seed": resolved["seed"]}
    return hashlib.sha256(json.dumps(what, sort_keys=True).encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Setting:
    """One config at one grid point."""

    name: str
    """The config's file stem: the setting's row in sweep.md."""
    config: str
    """The config's path, as given."""
    point: dict[str, Any]
    """The grid point, {key: value}; {} without --grid."""
    resolved: dict
    """The validated config (--set and the grid point applied) as a plain dict, with the config's own seed."""

    @property
    def label(self) -> str:
        return self.name + (f" {point_label(self.point)}" if self.point else "")

    @property
    def data_key(self) -> str | None:
        return data_key(self.resolved)


@dataclass(frozen=True)
class Trial:
    """One setting at one seed: the directory DIR/trials/<id>/."""

    setting: Setting
    seed: int

    @property
    def id(self) -> str:
        grid = f"-{_slug(point_label(self.setting.point))}" if self.setting.point else ""
        return f"{self.setting.name}{grid}-s{self.seed}"

    @property
    def resolved(self) -> dict:
        """The trial's config: the setting's with ``seed`` (and, once collected, ``data.buffer``) set."""
        return {**self.setting.resolved, "seed": self.seed}


@dataclass(frozen=True)
class Plan:
    """A sweep: its settings, seeds and verification sizes."""

    settings: tuple[Setting, ...]
    seeds: tuple[int, ...]
    grid: tuple[tuple[str, tuple[Any, ...]], ...]
    sets: tuple[str, ...]
    verify_states: int
    """``verify --states``: disturbed closed loops from the robust viability kernel per trial."""
    verify_optimality: int
    """``verify --optimality``: kernel states of the gap to each state's optimum per trial (0: none)."""

    @property
    def trials(self) -> list[Trial]:
        return [Trial(s, seed) for s in self.settings for seed in self.seeds]

    def data_groups(self) -> dict[str, dict]:
        """{data key: the config (a plain dict) the group's D_M is collected with}, in plan order."""
        groups: dict[str, dict] = {}
        for s in self.settings:
            if s.data_key is not None:
                groups.setdefault(s.data_key, s.resolved)
        return groups

    def to_json(self) -> dict:
        return {
            "format": PLAN_FORMAT,
            "seeds": list(self.seeds),
            "grid": [[k, list(v)] for k, v in self.grid],
            "sets": list(self.sets),
            "verify": {"states": self.verify_states, "optimality": self.verify_optimality},
            "settings": [
                {"name": s.name, "config": s.config, "point": s.point, "resolved": s.resolved} for s in self.settings
            ],
        }

    @classmethod
    def from_json(cls, raw: dict, source: str) -> Plan:
        try:
            if raw.get("format") != PLAN_FORMAT:
                raise ValueError(f"format {raw.get('format')!r}, expected {PLAN_FORMAT}")
            settings = tuple(Setting(s["name"], s["config"], dict(s["point"]), s["resolved"]) for s in raw["settings"])
            return cls(
                settings=settings,
                seeds=tuple(int(s) for s in raw["seeds"]),
                grid=tuple((k, tuple(v)) for k, v in raw["grid"]),
                sets=tuple(raw["sets"]),
                verify_states=int(raw["verify"]["states"]),
                verify_optimality=int(raw["verify"]["optimality"]),
            )
        except (AttributeError, KeyError, TypeError, ValueError) as e:
            raise UserError(f"{source}: not a sweep plan of sadp-mf ({e})") from None

    def difference(self, other: Plan) -> str | None:
        """What differs from ``other`` in what the trials compute (None: nothing); config paths may differ."""
        if self.seeds != other.seeds:
            return f"seeds {_seeds_text(other.seeds)} instead of {_seeds_text(self.seeds)}"
        if (self.verify_states, self.verify_optimality) != (other.verify_states, other.verify_optimality):
            return (
                f"--verify-states {other.verify_states} --verify-optimality {other.verify_optimality} instead of "
                f"{self.verify_states} and {self.verify_optimality}"
            )
        mine, theirs = [s.label for s in self.settings], [s.label for s in other.settings]
        if mine != theirs:
            return f"the settings {', '.join(theirs)} instead of {', '.join(mine)}"
        for a, b in zip(self.settings, other.settings, strict=True):
            if a.resolved != b.resolved:
                return f"the config of {a.label} (its YAML or --set changed)"
        return None


def _seeds_text(seeds: tuple[int, ...]) -> str:
    return ",".join(map(str, seeds[:6])) + (",..." if len(seeds) > 6 else "")


def build_plan(
    configs: list[Path],
    seeds: list[int],
    grid: list[tuple[str, list[Any]]],
    sets: list[str] | None = None,
    *,
    verify_states: int = 1000,
    verify_optimality: int = 200,
) -> Plan:
    """Validate every setting's and every trial's config (as ``sadp-mf run`` would) and return the plan.

    Raises:
        UserError: a missing or invalid config, a grid key that is no config key or a value it does not allow
            (``--grid KEY=VALUE: ...``), two configs with the same file stem, bad verification sizes.
    """
    if not configs:
        raise UserError("no CONFIG given: sadp-mf sweep CONFIG... --seeds 0-9 --out DIR")
    if not seeds:
        raise UserError(f"--seeds: no seed given; expected {SEEDS_HELP}")
    if verify_states < 1:
        raise UserError(f"--verify-states {verify_states}: must be >= 1")
    if verify_optimality < 0:
        raise UserError(f"--verify-optimality {verify_optimality}: must be >= 0 (0: no gap over states)")
    stems = [Path(c).stem for c in configs]
    for stem in stems:
        if stems.count(stem) > 1:
            raise UserError(f"two configs named {stem!r} ({', '.join(map(str, configs))}); give them different names")
    settings = []
    for path in configs:
        for values in itertools.product(*(v for _, v in grid)):
            point = dict(zip((k for k, _ in grid), values, strict=True))
            cfg = _load(Path(path), list(sets or []), point)
            if cfg.data.buffer is None:
                check_trainable(cfg, source=f"{path}: data.transitions")
            settings.append(Setting(Path(path).stem, str(path), point, _absolute_files(config_to_dict(cfg))))
    plan = Plan(
        settings=tuple(settings),
        seeds=tuple(seeds),
        grid=tuple((k, tuple(v)) for k, v in grid),
        sets=tuple(sets or ()),
        verify_states=verify_states,
        verify_optimality=verify_optimality,
    )
    for trial in plan.trials:  # the seed is a config key too (its bound: below 2**63)
        config_from_dict(trial.resolved, source=f"--seeds {trial.seed}")
    return plan


def _load(path: Path, sets: list[str], point: dict[str, Any]):
    """The config with --set, then the grid point, applied; a grid value's mistake names the grid key and value."""
    cfg = load_config(path, sets)  # the config and --set alone first: their mistakes are theirs
    if not point:
        return cfg
    for key, value in point.items():  # each value alone, then the point (keys that constrain each other)
        try:
            load_config(path, [*sets, _override(key, value)])
        except UserError as e:
            shown = value if isinstance(value, str) else json.dumps(value)
            raise UserError(f"--grid {key}={shown}: {str(e).removeprefix('--set ')}") from None
    try:
        return load_config(path, [*sets, *(_override(k, v) for k, v in point.items())])
    except UserError as e:
        raise UserError(f"--grid {point_label(point)}: {e}") from None


def _absolute_files(resolved: dict) -> dict:
    """The config's file keys (data.buffer, refine.states_file) as absolute paths: the trials may run in another
    working directory (a Ray worker's)."""
    out = {**resolved}
    for section, key in (("data", "buffer"), ("refine", "states_file")):
        value = out[section].get(key)
        if value is not None:
            out[section] = {**out[section], key: str(Path(value).resolve())}
    return out


def write_plan(plan: Plan, directory: Path) -> None:
    text = json.dumps(plan.to_json(), indent=1)
    atomic_write(directory / PLAN_FILE, lambda tmp: Path(tmp).write_text(text, encoding="utf-8"))


def read_plan(directory: Path) -> Plan:
    """DIR/sweep-plan.json; a missing or unreadable one is a user error."""
    path = Path(directory) / PLAN_FILE
    if not path.is_file():
        raise UserError(f"{directory}: no {PLAN_FILE} (not a sweep directory of sadp-mf)")
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise UserError(f"{path}: unreadable ({str(e).splitlines()[0][:120]})") from None
    if not isinstance(raw, dict):
        raise UserError(f"{path}: not a sweep plan of sadp-mf (not a JSON object)")
    return Plan.from_json(raw, str(path))
