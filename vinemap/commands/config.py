from __future__ import annotations

import click

from vinemap import config as cfg


@click.group()
def config() -> None:
    """Show the effective configuration."""


@config.command("show")
@click.option("--json", "as_json", is_flag=True, help="JSON instead of commented TOML.")
@click.option("--defaults", is_flag=True, help="The documented defaults only (no file, no environment).")
def show(as_json: bool, defaults: bool) -> None:
    """Print the effective config (file + VINEMAP_* environment + defaults), each setting documented."""
    try:
        effective = cfg.defaults() if defaults else cfg.load()
    except Exception as err:  # pydantic ValidationError or a TOML syntax error: say which file
        raise click.ClickException(f"invalid configuration ({cfg.config_path()}): {err}") from err
    if as_json:
        click.echo(effective.model_dump_json(indent=2))
    else:
        source = "the documented defaults" if defaults else f"file: {cfg.config_path()}"
        click.echo(f"# effective vinemap configuration ({source})")
        click.echo(cfg.to_toml(effective))
