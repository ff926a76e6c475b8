"""`zenpref bench ...`: measurements that print figures (nothing here asserts a speed)."""

from __future__ import annotations

import json

import typer

from zenpref.common.presets import PRESETS

bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks and measurements (figures only).")


def print_rows(rows: list[dict], as_json: bool) -> None:
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    columns = list(dict.fromkeys(key for row in rows for key in row))
    typer.echo(" | ".join(columns))
    for row in rows:
        typer.echo(" | ".join(str(row.get(c, "")) for c in columns))


@bench_app.command("losses")
def losses(
    preset: str = typer.Option("quadruped-walk", help=f"Preset: {', '.join(PRESETS)}."),
    episodes: int = typer.Option(20, help="Random-policy episodes in the bank."),
    labels: int = typer.Option(200, help="Scripted-oracle labels to train on."),
    epochs: int = typer.Option(20),
    seed: int = typer.Option(0),
    threads: int = typer.Option(2),
    json_out: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
) -> None:
    """Magnitudes of the CE, triplet and action-distance terms under several AD scalings."""
    from zenpref.bench.losses import measure

    print_rows(measure(preset, episodes, labels, epochs, seed, threads), json_out)


def register(app: typer.Typer) -> None:
    app.add_typer(bench_app, name="bench")
