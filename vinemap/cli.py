"""The ``vinemap`` command. Each subcommand lives in ``vinemap/commands/`` and is imported only when used,
so ``vinemap --help`` and the field commands stay quick (open3d and pycolmap load in seconds)."""

from __future__ import annotations

import importlib
import logging
import sys

import click

from vinemap.devices import register_virtual_devices

# name -> (module under vinemap.commands, attribute, one-line help shown by `vinemap --help`)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "config": ("config", "config", "Show the effective configuration."),
    "doctor": ("doctor", "doctor", "Check a field install, one line each, with the fix."),
    "gnss": ("gnss", "gnss", "Log or replay a GNSS receiver (NMEA)."),
    "camera": ("camera", "camera", "Talk to a Parrot Sequoia over PTP (info, capture, download, sunshine)."),
    "sim": ("sim", "sim", "Synthetic vineyard: worlds, passes, previews."),
    "capture": ("capture", "capture", "Run the capture daemon."),
    "start": ("capture", "start", "Start recording a row (asks the capture daemon)."),
    "stop": ("capture", "stop", "Stop recording the current row."),
    "status": ("capture", "status", "Show the capture daemon's status."),
    "detect": ("detect", "detect", "Stock segmentation: run, evaluate, train."),
    "bands": ("bands", "bands", "Sequoia bands: an aligned 4-band stack per capture."),
    "calibrate": ("reconstruct", "calibrate", "Calibrate a camera from ChArUco or chessboard images."),
    "reconstruct": ("reconstruct", "reconstruct", "3D stocks from a folder of images (SfM, dense, DBSCAN)."),
    "register": ("register", "register", "Register target stocks onto a reference row."),
    "process": ("worker", "process", "Process acquisitions (one folder or id, or all pending)."),
    "worker": ("worker", "worker", "Run the post-run processing worker."),
    "serve": ("serve", "serve", "Serve the REST API and pages."),
    "token": ("serve", "token", "Create API tokens."),
    "demo": ("demo", "demo", "The whole mission on synthetic hardware."),
}


class LazyGroup(click.Group):
    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(COMMANDS)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in COMMANDS:
            return None
        module, attr, _ = COMMANDS[cmd_name]
        try:
            mod = importlib.import_module(f"vinemap.commands.{module}")
        except ModuleNotFoundError as err:
            if err.name == f"vinemap.commands.{module}":
                return None  # not built yet
            raise
        return getattr(mod, attr, None)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        rows = [(name, COMMANDS[name][2]) for name in self.list_commands(ctx) if self.get_command(ctx, name)]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-v", "--verbose", count=True, help="More log output (-vv for debug).")
@click.version_option(package_name="vinemap")
def main(verbose: int) -> None:
    """vinemap: vine-by-vine mapping with a Parrot Sequoia, GNSS and a post-run worker."""
    level = logging.WARNING - 10 * verbose
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    register_virtual_devices()


if __name__ == "__main__":
    main()
