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


@bench_app.command("e2e")
def e2e(
    preset: str = typer.Option("smoke", help=f"Preset: {', '.join(PRESETS)}."),
    method: str = typer.Option("ours"),
    seeds: int = typer.Option(3, min=1, help="Seeds 1..N, each run both ways."),
    actors: int = typer.Option(1, min=1),
    sets: list[str] = typer.Option([], "--set", help="Config overrides, SECTION.FIELD=VALUE."),
    json_out: bool = typer.Option(False, "--json"),
) -> None:
    """Wall time and final return of the same budget, serial driver vs distributed run."""
    from zenpref.bench.e2e import measure

    result = measure(preset, method, tuple(range(1, seeds + 1)), actors, tuple(sets))
    if json_out:
        typer.echo(json.dumps(result, indent=2))
        return
    print_rows(result["runs"], False)
    typer.echo(json.dumps(result["summary"], indent=2))


def register(app: typer.Typer) -> None:
    app.add_typer(bench_app, name="bench")
