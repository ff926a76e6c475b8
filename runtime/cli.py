"""The `zenpref` command line: each command builds a config and calls one `run` function."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import typer

from zenpref.common.config import ConfigError, ExperimentConfig
from zenpref.common.presets import PRESETS, resolve

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="zenpref: preference-based RL (PEBBLE + unlabeled-data losses) over Eclipse Zenoh.",
)

PRESET_HELP = f"Preset: {', '.join(PRESETS)}."
SET_HELP = (
    "Override a config field, SECTION.FIELD=VALUE (repeatable), e.g. reward.max_feedback=200."
)


def fail(message: str, code: int = 2) -> None:
    typer.secho(f"zenpref: {message}", err=True, fg=typer.colors.RED)
    raise typer.Exit(code)


def build_config(
    preset: str, method: str, seed: int | None, steps: int | None, sets: list[str], name: str | None
) -> ExperimentConfig:
    overrides = list(sets)
    if steps is not None:
        overrides.append(f"schedule.total_env_steps={steps}")
    try:
        return resolve(preset, method, overrides, seed=seed, name=name or f"{preset}-{method}")
    except ConfigError as err:
        fail(str(err))
        raise  # unreachable; keeps type checkers content


def default_run_dir(cfg: ExperimentConfig) -> Path:
    return Path("runs") / f"{cfg.name}-s{cfg.seed}-{time.strftime('%Y%m%d-%H%M%S')}"


@app.command()
def run(
    preset: str = typer.Option("smoke", help=PRESET_HELP),
    method: str = typer.Option("ours", help="sac-gt, pebble, triplet, ad, ours or surf."),
    seed: int = typer.Option(None, help="Experiment seed (default: the preset's)."),
    steps: int = typer.Option(None, help="Total env steps (default: the preset's)."),
    sets: list[str] = typer.Option([], "--set", help=SET_HELP),
    run_dir: Path = typer.Option(
        None, help="Where to write the run (default: runs/NAME-sSEED-TIME)."
    ),
    name: str = typer.Option(None, help="Run name (default: PRESET-METHOD)."),
    serial: bool = typer.Option(False, help="Run every role in this process, in lock-step."),
) -> None:
    """Run an experiment: every role, on this machine."""
    cfg = build_config(preset, method, seed, steps, sets, name)
    directory = run_dir or default_run_dir(cfg)
    if not serial:
        fail("the distributed runtime is not built yet; use --serial")
    from zenpref.runtime.serial import run_serial

    typer.echo(
        f"zenpref: {cfg.method} on {cfg.env.task}, {cfg.schedule.total_env_steps} env steps, serial"
    )
    try:
        result = run_serial(cfg, directory, progress=typer.echo)
    except FileExistsError as err:
        fail(str(err))
    final = result.evals[-1].true_return if result.evals else float("nan")
    typer.echo(
        f"done in {result.wall_s:.0f}s: {result.env_steps} env steps, {result.updates} updates, "
        f"{result.labels} labels, final eval return {final:.1f}\nrun directory: {directory}"
    )


@app.command()
def config(
    preset: str = typer.Option("smoke", help=PRESET_HELP),
    method: str = typer.Option("ours"),
    seed: int = typer.Option(None),
    sets: list[str] = typer.Option([], "--set", help=SET_HELP),
) -> None:
    """Print the resolved config as JSON (what a run would use)."""
    typer.echo(build_config(preset, method, seed, None, sets, None).to_json())


bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks and measurements (figures only).")
app.add_typer(bench_app, name="bench")


def print_rows(rows: list[dict], as_json: bool) -> None:
    import json

    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    columns = list(dict.fromkeys(key for row in rows for key in row))
    typer.echo(" | ".join(columns))
    for row in rows:
        typer.echo(" | ".join(str(row.get(c, "")) for c in columns))


@bench_app.command("losses")
def bench_losses(
    preset: str = typer.Option("quadruped-walk", help=PRESET_HELP),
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


def main() -> None:
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)


if __name__ == "__main__":
    main()
