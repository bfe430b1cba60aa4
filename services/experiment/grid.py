"""The experiment file: a grid of methods x max heights x seeds x variants, one run per cell.

An experiment file is TOML::

    name = "paper"                  # runs go to <root>/paper/<cell>/
    preset = "paper"
    runner = "local"                # local (in process, as `gspl train`) | cluster (`gspl up`)
    actors = 2                      # cluster only; default cluster.actors of the config
    methods = ["ours", "uvfa"]      # run.method values
    max_heights = [1, 3, 5]
    seeds = [0, 1, 2]
    env_steps_per_height = 50_000   # or env_steps = N; neither: the config's run.env_steps
    overrides = ["run.device=cuda"] # "section.key=value", every cell

    [[variants]]                    # optional: each cell once per variant
    name = "bf16"
    overrides = ["learner.precision=bf16"]

A cell is named ``<method>-h<height>-s<seed>`` (``-<variant>`` appended when there are
variants) and is the run of that name. Cells are ordered seed by seed, then by height,
method and variant, so a grid stopped half way holds whole seeds. Every cell's
configuration is built by ``common.config.load_config`` when the file is loaded, so a bad
method, key or value is refused before any work, naming the cell.
"""

from __future__ import annotations

import difflib
import fnmatch
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.config import (
    Config,
    ConfigError,
    available_presets,
    load_config,
)

RUNNERS = ("local", "cluster")
KEYS = frozenset(
    {
        "name",
        "preset",
        "runner",
        "actors",
        "methods",
        "max_heights",
        "seeds",
        "variants",
        "overrides",
        "env_steps_per_height",
        "env_steps",
    }
)
VARIANT_KEYS = frozenset({"name", "overrides"})
AXES = {
    "run.name": "the cell name",
    "run.method": "methods",
    "run.max_height": "max_heights",
    "run.seed": "seeds",
}
"""Keys the grid sets itself: an override may not set them (dotted key -> where they go)."""
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
SHOWN_PROBLEMS = 12


class ExperimentError(ValueError):
    """A bad experiment file: the message names the file, and the cell or key at fault."""


@dataclass(frozen=True)
class Variant:
    """A named set of overrides, applied to every cell of the grid."""

    name: str
    overrides: tuple[str, ...]


@dataclass(frozen=True)
class Cell:
    """One run of the grid and its resolved configuration."""

    name: str
    method: str
    max_height: int
    seed: int
    variant: str  # "" when the file has no variants
    overrides: tuple[str, ...]  # what load_config gets after run.name (and `gspl up` after it)
    cfg: Config

    @property
    def env_steps(self) -> int:
        """The cell's env-step budget."""
        return self.cfg.run.env_steps

    @property
    def updates(self) -> float:
        """Learner updates at the configured ratio: env steps x updates per env step."""
        return self.env_steps * self.cfg.learner.updates_per_env_step


@dataclass(frozen=True)
class Experiment:
    """A validated experiment file expanded into its cells."""

    name: str
    source: Path
    preset: str
    runner: str
    actors: int | None  # cluster only
    cells: tuple[Cell, ...]


def load_experiment(path: Path, select: Sequence[str] = ()) -> Experiment:
    """Read, validate and expand ``path``; ``select`` (globs over cell names) keeps only the
    matching cells, and only those are built. Raises ExperimentError before any work."""
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ExperimentError(f"experiment file not found: {path}") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ExperimentError(f"{path}: cannot read: {exc}") from None
    try:
        return parse_experiment(doc, path, select)
    except ExperimentError as exc:
        raise ExperimentError(f"{path}: {exc}") from None


def parse_experiment(
    doc: Mapping[str, Any], source: Path, select: Sequence[str] = ()
) -> Experiment:
    """An Experiment from a parsed experiment file (see the module docstring)."""
    _check_keys(doc, KEYS, "")
    name = _name(_required(doc, "name", str), "name")
    preset = _required(doc, "preset", str)
    if preset not in available_presets():
        raise ExperimentError(
            f"preset: unknown preset {preset!r}; available: {', '.join(available_presets())}"
        )
    runner = _optional(doc, "runner", str, "local")
    if runner not in RUNNERS:
        raise ExperimentError(f"runner: must be one of {'|'.join(RUNNERS)}, got {runner!r}")
    actors = _optional(doc, "actors", int, None)
    if actors is not None and (runner != "cluster" or actors < 1):
        raise ExperimentError(f"actors: a count >= 1 for runner 'cluster' only, got {actors!r}")
    methods = _axis(doc, "methods", str)
    heights = _axis(doc, "max_heights", int)
    seeds = _axis(doc, "seeds", int)
    budget = _budget(doc)
    common = _overrides(doc.get("overrides", []), "overrides", budget is not None)
    variants = _variants(doc.get("variants", []), budget is not None)
    specs = [
        (method, height, seed, variant)
        for seed in seeds
        for height in heights
        for method in methods
        for variant in variants or [None]
    ]
    chosen = [s for s in specs if _selected(_cell_name(*s), select)]
    if not chosen:
        raise ExperimentError(f"no cell matches {', '.join(select)}")
    cells, problems = [], []
    for method, height, seed, variant in chosen:
        cell_name = _cell_name(method, height, seed, variant)
        sets = [f"run.method={method}", f"run.max_height={height}", f"run.seed={seed}"]
        if budget is not None:
            per_height, fixed = budget
            sets.append(f"run.env_steps={fixed if per_height is None else per_height * height}")
        sets += common
        if variant is not None:
            sets += variant.overrides
        if actors is not None:
            sets.append(f"cluster.actors={actors}")
        try:
            cfg = load_config(preset, None, [f"run.name={cell_name}", *sets])
        except ConfigError as exc:
            problems.append(f"cell {cell_name!r}: {exc}")
            continue
        cells.append(
            Cell(
                cell_name,
                method,
                height,
                seed,
                variant.name if variant is not None else "",
                tuple(sets),
                cfg,
            )
        )
    if problems:
        more = len(problems) - SHOWN_PROBLEMS
        shown = problems[:SHOWN_PROBLEMS] + ([f"... and {more} more"] if more > 0 else [])
        raise ExperimentError(f"{len(problems)} bad cells:\n  " + "\n  ".join(shown))
    return Experiment(name, source, preset, runner, actors, tuple(cells))


def _cell_name(method: str, height: int, seed: int, variant: Variant | None) -> str:
    base = f"{method}-h{height}-s{seed}"
    return base if variant is None else f"{base}-{variant.name}"


def _selected(cell_name: str, select: Sequence[str]) -> bool:
    return not select or any(fnmatch.fnmatchcase(cell_name, pattern) for pattern in select)


def _check_keys(table: Mapping[str, Any], allowed: frozenset[str], where: str) -> None:
    for key in table:
        if key not in allowed:
            close = difflib.get_close_matches(key, sorted(allowed), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ExperimentError(f"{where}unknown key {key!r}{hint}")


def _required(doc: Mapping[str, Any], key: str, typ: type, where: str = "") -> Any:
    if key not in doc:
        raise ExperimentError(f"{where}{key}: missing")
    return _typed(doc[key], typ, f"{where}{key}")


def _optional(doc: Mapping[str, Any], key: str, typ: type, default: Any) -> Any:
    return _typed(doc[key], typ, key) if key in doc else default


def _typed(value: Any, typ: type, where: str) -> Any:
    if type(value) is not typ:  # a bool is no int here
        raise ExperimentError(f"{where}: expected {typ.__name__}, got {value!r}")
    return value


def _name(value: str, where: str) -> str:
    if not NAME.fullmatch(value):
        raise ExperimentError(
            f"{where}: letters, digits, '_', '.' or '-', starting with a letter or digit; "
            f"got {value!r}"
        )
    return value


def _axis(doc: Mapping[str, Any], key: str, typ: type) -> list[Any]:
    values = _required(doc, key, list)
    if not values:
        raise ExperimentError(f"{key}: must not be empty")
    for i, value in enumerate(values):
        _typed(value, typ, f"{key}[{i}]")
    duplicates = sorted({str(v) for v in values if values.count(v) > 1})
    if duplicates:
        raise ExperimentError(f"{key}: listed twice: {', '.join(duplicates)}")
    return values


def _budget(doc: Mapping[str, Any]) -> tuple[int | None, int | None] | None:
    """(env steps per unit of height, fixed env steps): one of them set, or None for neither."""
    per_height = _optional(doc, "env_steps_per_height", int, None)
    fixed = _optional(doc, "env_steps", int, None)
    if per_height is not None and fixed is not None:
        raise ExperimentError("give env_steps_per_height or env_steps, not both")
    for key, value in (("env_steps_per_height", per_height), ("env_steps", fixed)):
        if value is not None and value < 1:
            raise ExperimentError(f"{key}: must be >= 1, got {value!r}")
    return None if per_height is None and fixed is None else (per_height, fixed)


def _overrides(value: Any, where: str, has_budget: bool) -> list[str]:
    items = _typed(value, list, where)
    for i, item in enumerate(items):
        _typed(item, str, f"{where}[{i}]")
        dotted = item.partition("=")[0].strip()
        if dotted in AXES:
            raise ExperimentError(
                f"{where}[{i}]: {item!r} sets {dotted}, which the grid sets ({AXES[dotted]})"
            )
        if dotted == "run.env_steps" and has_budget:
            raise ExperimentError(
                f"{where}[{i}]: {item!r} conflicts with the file's env-step budget rule"
            )
    return items


def _variants(value: Any, has_budget: bool) -> list[Variant]:
    variants: list[Variant] = []
    for i, table in enumerate(_typed(value, list, "variants")):
        where = f"variants[{i}]"
        _typed(table, dict, where)
        _check_keys(table, VARIANT_KEYS, f"{where}: ")
        name = _name(_required(table, "name", str, f"{where}."), f"{where}.name")
        if any(v.name == name for v in variants):
            raise ExperimentError(f"{where}.name: {name!r} listed twice")
        overrides = _overrides(table.get("overrides", []), f"{where}.overrides", has_budget)
        variants.append(Variant(name, tuple(overrides)))
    return variants
