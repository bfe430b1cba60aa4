"""`gspl config ...`: show the resolved configuration; the shared config flags of every command."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Annotated

import typer

from common.config import (
    Config,
    ConfigError,
    config_to_dict,
    dump_toml,
    load_config,
)
from services.cli.choices import DEFAULT_PRESET, PRESET_HELP

config_app = typer.Typer(help="Inspect the run configuration.", no_args_is_help=True)

# The config flags, shared by every command that takes a config (`gspl train`, `gspl actor`, ...).
RunOption = Annotated[str, typer.Option("--run", help="Run name: keys gspl/<name>/, runs/<name>/.")]
RootOption = Annotated[Path, typer.Option("--root", help="Folder of runs.")]
PresetOption = Annotated[str, typer.Option("--preset", "-p", help=PRESET_HELP)]
ConfigFileOption = Annotated[
    Path | None,
    typer.Option("--config", "-c", help="TOML file laid over the preset (e.g. a saved run)."),
]
OverridesOption = Annotated[
    list[str] | None,
    typer.Option("--set", "-s", help="Override as section.key=value; repeatable."),
]


def resolve_config(
    preset: str | None,
    config_file: Path | None,
    overrides: Sequence[str] | None,
) -> Config:
    """load_config for a command: on a ConfigError print it to stderr and exit with code 2."""
    try:
        return load_config(preset, config_file, overrides or ())
    except ConfigError as e:
        typer.echo(f"config error: {e}", err=True)
        raise typer.Exit(2) from None


def check_tensorboard_installed(cfg: Config) -> None:
    """Refuse (exit 2) a run with ``run.tensorboard`` when its package is not installed."""
    from services.learner.tensorboard import check_tensorboard

    if cfg.run.tensorboard:
        try:
            check_tensorboard()
        except ValueError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None


@config_app.command("show")
def show(
    preset: PresetOption = DEFAULT_PRESET,
    config_file: ConfigFileOption = None,
    overrides: OverridesOption = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON instead of TOML.")] = False,
) -> None:
    """Print the resolved configuration: defaults < preset < --config file < --set overrides."""
    cfg = resolve_config(preset, config_file, overrides)
    if as_json:
        typer.echo(json.dumps(config_to_dict(cfg), indent=2))
    else:
        typer.echo(dump_toml(cfg), nl=False)
