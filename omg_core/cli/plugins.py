"""``omg plugins``: what is installed, what each plugin provides, and which plugins are broken."""

from __future__ import annotations

import json
import logging
from typing import Any

import typer

from omg_core.cli.options import JsonOption

plugins_app = typer.Typer(
    name="plugins",
    help="Installed OMG plugins and the modalities they provide.",
    no_args_is_help=True,
)


def register(app: typer.Typer) -> None:
    app.add_typer(plugins_app, name="plugins")


def plugin_listing() -> list[dict[str, Any]]:
    """One dict per plugin (the ``--json`` output): package, version, status, error, and its modalities in detail."""
    from omg_core.plugins import list_modalities, plugin_report

    specs = list_modalities()
    listing: list[dict[str, Any]] = []
    for info in plugin_report():
        entry = info.to_dict()
        modalities = []
        for name in info.modalities:
            spec = specs[name]
            config = spec.default_config()
            modalities.append(
                {
                    "name": name,
                    "interface": spec.interface,
                    "input_dim": spec.input_dim(config),
                    "dropout": config.dropout,
                    "guidance_scale": config.guidance_scale,
                    "config": config.model_dump(mode="json"),
                    "signals": [{"name": signal.name, **signal.describe()} for signal in spec.signals],
                }
            )
        entry["modalities"] = modalities
        listing.append(entry)
    return listing


@plugins_app.command("list")
def list_plugins(json_output: JsonOption = False) -> None:
    """List installed plugins and their modalities (name, interface, input dim, dropout, guidance, package, status).

    A plugin that fails to load is listed as broken with its error instead of
    stopping the command; set OMG_STRICT_PLUGINS=1 to make it an error.
    """
    _load_plugins_quietly()
    listing = plugin_listing()
    if json_output:
        typer.echo(json.dumps(listing, indent=2))
        return
    _print_tables(listing)


def _load_plugins_quietly() -> None:
    """Load plugins without the per-plugin warnings: this command reports broken plugins itself."""
    from omg_core.plugins import load_plugins

    logger = logging.getLogger("omg.plugins")
    previous = logger.level
    logger.setLevel(logging.ERROR)
    try:
        load_plugins()
    finally:
        logger.setLevel(previous)


def _package_label(entry: dict[str, Any]) -> str:
    if entry["package"] is None:
        return "(in-process)"
    return f"{entry['package']} {entry['version']}" if entry["version"] else entry["package"]


def _print_tables(listing: list[dict[str, Any]]) -> None:
    from rich.console import Console
    from rich.markup import escape
    from rich.table import Table

    console = Console()
    if not listing:
        console.print('No omg plugins installed (entry-point group "omg").')
        return

    modalities = Table(title="Modalities", title_justify="left")
    for column in ("Modality", "Interface", "Input dim", "Dropout", "Guidance", "Plugin", "Package"):
        numeric = column in {"Input dim", "Dropout", "Guidance"}
        modalities.add_column(column, overflow="fold", justify="right" if numeric else "left")
    trackers = Table(title="Trackers", title_justify="left")
    for column in ("Tracker", "Plugin", "Package"):
        trackers.add_column(column, overflow="fold")
    tasks = Table(title="Eval tasks (omg eval --task NAME)", title_justify="left")
    for column in ("Task", "Plugin", "Package"):
        tasks.add_column(column, overflow="fold")
    signals = Table(title="Recorded signals (omg data build)", title_justify="left")
    for column in ("Signal", "Channels", "Modality", "Package"):
        signals.add_column(column, overflow="fold", justify="right" if column == "Channels" else "left")
    not_loaded: list[str] = []

    for entry in listing:
        package = escape(_package_label(entry))
        plugin = escape(entry["name"])
        if entry["status"] != "ok":
            style = "red" if entry["status"] == "broken" else "dim"
            not_loaded.append(
                f"[{style}]{entry['status']}[/{style}] [bold]{plugin}[/bold] ({package}): {escape(entry['error'] or '')}"
            )
            continue
        for modality in entry["modalities"]:
            modalities.add_row(
                escape(modality["name"]),
                modality["interface"],
                str(modality["input_dim"]),
                f"{modality['dropout']:g}",
                f"{modality['guidance_scale']:g}",
                plugin,
                package,
            )
            for signal in modality["signals"]:
                signals.add_row(escape(signal["name"]), str(signal["channels"]), escape(modality["name"]), package)
        for tracker in entry["trackers"]:
            trackers.add_row(escape(tracker), plugin, package)
        for task in entry["eval_tasks"]:
            tasks.add_row(escape(task), plugin, package)

    for table in (modalities, signals, tasks, trackers):
        if table.row_count:
            console.print(table)
    if not modalities.row_count:
        console.print("No modalities registered.")
    if not_loaded:
        console.print("Plugins not loaded:")
        for line in not_loaded:
            console.print(f"  {line}")
