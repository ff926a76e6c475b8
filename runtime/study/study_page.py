"""What a study leaves behind, rewritten after every finished run: the machine-readable
`cpu-study.json`, the figures, and the results page with the pilot's check and the verdicts."""

from __future__ import annotations

import contextlib
import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from zenpref.bench.common import machine  # noqa: E402
from zenpref.common.baselines import random_policy_return  # noqa: E402
from zenpref.runtime.study import bpref_row, study_history  # noqa: E402
from zenpref.runtime.study.analysis import (  # noqa: E402
    Run,
    bootstrap_difference,
    interval_text,
    load_run,
    mean_band,
    normalized_auc,
)
from zenpref.runtime.study.feedback_efficiency import efficiency_lines  # noqa: E402
from zenpref.runtime.study.plots import COLORS, METHOD_ORDER, figure  # noqa: E402
from zenpref.runtime.study.study import CPU_STUDY, Study, StudyTask, jobs, labels_of, middle  # noqa: E402
from zenpref.runtime.study.study_verdicts import plain_words, recovery_table, table, verdicts  # noqa: E402
from zenpref.runtime.study.sweep import code_version  # noqa: E402

Grouped = dict[int, dict[str, list[Run]]]  # labels -> method -> runs
FIELD_METHODS = (
    "## The field's methods on the same task\n\n"
    "RIME against PEBBLE with a mislabelling teacher (ε = 0.1, 0.3), and RUNE, QPA and RIME at 40 "
    "labels, on this cell's first 10 seeds: [cpu-extended.md](cpu-extended.md), made by "
    "`zenpref reproduce cpu --extended` (the 5-seed grid on the old cell: "
    "[cpu-extended-v1.md](cpu-extended-v1.md))."
)
SECOND_TASK = (
    "## A second task\n\n"
    "pebble and ours on `dmc:walker-walk` at 20 and 40 labels, 10 seeds a cell, beside SAC on the "
    "true reward: [cpu-2.md](cpu-2.md), made by `zenpref reproduce cpu --task walker-walk`; the "
    "task was chosen by the pilots' rule on sac-gt and pebble alone, before any run of ours "
    "([pilot-walker-walk-10seeds-labels-20-40.md](pilot-walker-walk-10seeds-labels-20-40.md))."
)


def _clean(value: float) -> float | None:
    return None if value is None or math.isnan(value) else round(float(value), 4)


def wall_s(run: Run) -> float | None:
    """The run's share of its process's wall time: a pack of N seeds' wall over N (what a run
    costs a core), a single run's wall."""
    try:
        result = json.loads((run.path / "result.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None
    return core_seconds(result)


def core_seconds(result: dict) -> float | None:
    """A cell's `result.json`: its share of its process's wall time (a pack's wall over its seeds)."""
    wall = result.get("wall_s")
    return None if wall is None else wall / max(int(result.get("pack", 1)), 1)


def record(run: Run, labels: int) -> dict:
    return {
        "method": run.method,
        "labels": 0 if run.method == "sac-gt" else labels,
        "seed": run.seed,
        "final_return": _clean(run.returns[-1]),
        "mean_return": _clean(normalized_auc(run)),
        "heldout_accuracy": _clean(run.heldout_accuracy),
        "pearson": _clean(run.pearson),
        "spearman": _clean(run.spearman),
        "labels_used": int(run.labels[-1]),
        "wall_s": wall_s(run),
    }


def finished(study: Study, grid: Path, task: StudyTask, full: bool) -> Grouped:
    """The finished runs of one task, by budget and method; sac-gt is filed under every budget."""
    out: Grouped = {labels: {} for labels in task.budgets}
    for job in jobs(study, grid, full):
        mine = str(job.run_dir).startswith(str(grid / task.name))
        if not mine or not (job.run_dir / "result.json").exists():
            continue
        run = load_run(job.run_dir)
        if run is None:
            continue
        targets = task.budgets if run.method == "sac-gt" else (labels_of(job.run_dir),)
        for labels in targets:
            out[labels].setdefault(run.method, []).append(run)
    return out


def task_json(task: StudyTask, at: Grouped) -> dict:
    runs = []
    for labels, groups in at.items():
        for method, group in groups.items():
            if method == "sac-gt" and labels != middle(task):
                continue  # listed once
            runs += [record(r, labels) for r in group]
    overrides = list(task.overrides)
    return {"task": _task_id(task, at), "preset": task.preset, "overrides": overrides,
            "budgets": list(task.budgets), "runs": runs}  # fmt: skip


def _task_id(task: StudyTask, at: Grouped) -> str:
    for groups in at.values():
        for group in groups.values():
            return group[0].task
    return task.name


def _methods(at: Grouped) -> list[str]:
    present = {m for groups in at.values() for m in groups}
    return [m for m in METHOD_ORDER if m in present]


def _band(values: list[float]) -> tuple[float, float]:
    mean, half = mean_band(np.array(values, float)[:, None])
    return float(mean[0]), float(half[0])


def budget_figure(at: Grouped, attr: str, ylabel: str, title: str, path: Path) -> Path:
    """attr of each run (its final value) against the label budget, mean and 95 % band."""
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for method in _methods(at):
        color = COLORS.get(method)
        if method == "sac-gt":
            if attr == "final_return":
                mean, half = _band([r.returns[-1] for r in next(iter(at.values()))["sac-gt"]])
                ax.axhline(mean, color=color, ls="--", label="sac-gt (true reward)")
                ax.axhspan(mean - half, mean + half, color=color, alpha=0.08)
            continue
        xs, means, halves = [], [], []
        for labels, groups in sorted(at.items()):
            values = [_value(r, attr) for r in groups.get(method, [])]
            values = [v for v in values if not math.isnan(v)]
            if values:
                mean, half = _band(values)
                xs.append(labels), means.append(mean), halves.append(half)
        if xs:
            m, h = np.array(means), np.array(halves)
            ax.plot(xs, m, marker="o", color=color, label=method)
            ax.fill_between(xs, m - h, m + h, color=color, alpha=0.15)
    ax.set_xlabel("label budget")
    ax.set_xticks(sorted(at))
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def _value(run: Run, attr: str) -> float:
    return float(run.returns[-1]) if attr == "final_return" else float(getattr(run, attr))


def figures(task: StudyTask, at: Grouped, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    paths = [
        budget_figure(at, "final_return", "final return (mean, 95 % band)",
                      f"{task.name}: final return vs labels", out / "final_return_vs_labels.png"),
        budget_figure(at, "heldout_accuracy", "held-out preference accuracy (final)",
                      f"{task.name}: reward recovery vs labels", out / "heldout_accuracy_vs_labels.png"),
        budget_figure(at, "spearman", "Spearman, learned vs true reward (final)",
                      f"{task.name}: reward recovery vs labels", out / "spearman_vs_labels.png"),
    ]  # fmt: skip
    for labels, groups in sorted(at.items()):
        runs = [r for group in groups.values() for r in group]
        if runs:
            fig = figure(runs, "returns", "steps", "true return (eval, mean and 95 % band)",
                         f"{task.name}, {labels} labels: return vs env steps")  # fmt: skip
            path = out / f"returns_vs_steps_labels-{labels}.png"
            fig.savefig(path, dpi=120)
            plt.close(fig)
            paths.append(path)
    return paths


def results_table(at: Grouped) -> list[str]:
    runs = [r for groups in at.values() for group in groups.values() for r in group]
    metaworld = bool(runs) and runs[0].task.startswith("metaworld:")
    lines = [
        "| labels | method | seeds | final return (95 % CI) | mean return over training "
        "| held-out accuracy | Pearson | Spearman |" + (" final success |" if metaworld else ""),
        "|---|---|---|---|---|---|---|---|" + ("---|" if metaworld else ""),
    ]
    for labels, groups in sorted(at.items()):
        for method in _methods(at):
            group = groups.get(method, [])
            if not group or (method == "sac-gt" and labels != min(at)):
                continue
            final, half = _band([r.returns[-1] for r in group])
            cells = [str(labels) if method != "sac-gt" else "— (true reward)", method, str(len(group))]
            cells += [f"{final:.1f} ± {half:.1f}", f"{np.mean([normalized_auc(r) for r in group]):.1f}"]
            for attr in ("heldout_accuracy", "pearson", "spearman"):
                values = [v for r in group if not math.isnan(v := getattr(r, attr))]
                cells.append(f"{np.mean(values):.2f}" if values else "—")
            if metaworld:
                cells.append(f"{np.mean([r.success[-1] for r in group]):.2f}")
            lines.append("| " + " | ".join(cells) + " |")
    return lines


def bottleneck_table(at: Grouped, random_return: float) -> list[str]:
    """The pilot's test, on the study's own runs: is pebble short of sac-gt at each budget, and
    does it learn at all (above the random policy)?"""
    lines = [
        "| labels | pebble final return | sac-gt final return | sac-gt − pebble (95 % CI) "
        f"| labels the bottleneck? | pebble above random ({random_return:.1f})? | core-seconds per run |",
        "|---|---|---|---|---|---|---|",
    ]
    for labels, groups in sorted(at.items()):
        sac, pebble = groups.get("sac-gt", []), groups.get("pebble", [])
        if not sac or not pebble:
            continue
        a, b = np.array([r.returns[-1] for r in sac]), np.array([r.returns[-1] for r in pebble])
        d = bootstrap_difference(a, b)
        walls = [w for r in pebble + sac if (w := wall_s(r)) is not None]
        wall = f"{min(walls):.0f}–{max(walls):.0f}" if walls else "—"
        lines.append(
            f"| {labels} | {b.mean():.1f} (n={len(b)}) | {a.mean():.1f} (n={len(a)}) "
            f"| {interval_text(d)} "
            f"| {_yes(d['ci_low'] > 0)} | {_yes(b.mean() > random_return)} | {wall} |"
        )
    return lines


def _yes(flag: bool) -> str:
    return "yes" if flag else "no"


def coverage(study: Study, grid: Path, full: bool) -> tuple[int, int, float, list[str]]:
    """Runs finished, runs planned, their run time, and the code versions they ran."""
    planned = jobs(study, grid, full)
    walls, codes = [], set()
    for job in planned:
        with contextlib.suppress(OSError, json.JSONDecodeError):
            result = json.loads((job.run_dir / "result.json").read_text())
            if (share := core_seconds(result)) is not None:
                walls.append(share)
                codes.add(result.get("code", "not recorded"))
    return len(walls), len(planned), float(sum(walls)), sorted(codes)


def write(study: Study, grid: Path, full: bool, command: str, out: Path, parallel: int) -> None:
    main = finished(study, grid, study.main, full)
    sanity = finished(study, grid, study.sanity, full) if study.sanity is not None else None
    data = task_json(study.main, main)
    if sanity is not None:
        data["sanity"] = task_json(study.sanity, sanity)
    data["grid"] = "full" if full else "reduced"
    json_path = out.with_name(study.json_name or f"{out.stem}-study.json")
    json_path.write_text(json.dumps(data, indent=1) + "\n")
    if not any(main.values()):
        return
    figures_dir = out.parent / (out.stem + "-figures")
    paths = figures(study.main, main, figures_dir)
    found = verdicts(main)
    done_count, planned, run_seconds, codes = coverage(study, grid, full)
    first = next(r for groups in main.values() for group in groups.values() for r in group)
    rand = random_policy_return(first.task, episodes=10, seed=0, metaworld_mode=first.metaworld_mode)
    m = machine()
    at_middle = ", ".join(("sac-gt", *study.middle_methods))
    shape = f"{', '.join(study.core_methods)} at every budget, {at_middle} at {middle(study.main)} labels"
    if full and study.middle_methods:
        shape += " and the others at every budget too (--full)"
    lines = [
        f"# zenpref on two CPU cores: where unlabeled data pays, on `{data['task']}`",
        "",
        f"Made by `{command}` on {m['cpu']}, {m['cpus']} cores, torch {m['torch']}; the runs' code at "
        f"commit(s) {', '.join(f'`{c}`' for c in codes)}, this page rendered at `{code_version()}`. "
        f"{done_count} of {planned} planned runs finished ({run_seconds / 3600:.1f} core-hours, "
        f"{parallel} process{'es' if parallel != 1 else ''} at a time); this page and "
        f"`{json_path.name}` are rewritten as they finish.",
        "",
        study.why,
        "",
        f"**The grid.** Label budgets {list(study.main.budgets)}; {_seed_counts(study)}; "
        f"{shape}. {' '.join(study.sizing.split())} sac-gt uses no labels: its runs serve every "
        f"budget. Random-policy return: {rand:.1f}.",
        "",
        "## Are the labels the bottleneck? (the pilot's test, on the grid's own runs)",
        "",
        *bottleneck_table(main, rand),
        "",
        "## Results",
        "",
        *results_table(main),
        "",
        *[f"![{p.stem}]({figures_dir.name}/{p.name})" for p in paths],
        "",
        "## The paper's claims at each budget",
        "",
        "Final return at the last evaluation, difference of means over seeds, 95 % bootstrap interval "
        "(10 000 draws). A `>` claim **holds** when the interval lies above 0 and is **reversed** when "
        "it lies below; a `≥` claim **fails** when it lies below 0 and cannot be established with this "
        "many seeds otherwise (it reads *not resolved* unless the interval lies above 0). The mean "
        "return over training is shown beside it, not judged.",
        "",
        *table(found),
        "",
        "### In plain words",
        "",
        *plain_words(found),
        *efficiency_lines(main),
        "",
        "### Reward recovery beside each claim (the final reward model of each run)",
        "",
        "Held-out accuracy on the reward service's held-out pairs (perfectly rational labels of the "
        "true reward) and the Spearman correlation of predicted with true segment returns "
        "(measured by the oracle), for the better and the worse side of each claim; shown, not judged.",
        "",
        *recovery_table(found, main),
        "",
    ]
    if study.reference:
        reference = bpref_row.section(
            out.parent / study.reference, middle(study.main), main[middle(study.main)]
        )
        lines += [*reference, ""] if reference else []
    if study.earlier[0]:
        json_name, page = study.earlier
        history = study_history.section(out.parent / json_name, page, main, study.changed)
        lines += [*history, ""] if history else []
    if sanity is not None:
        lines += [
            f"## Sanity row: `{_task_id(study.sanity, sanity)}` at {middle(study.sanity)} labels",
            "",
            *results_table(sanity),
            "",
        ]
    if study.main == CPU_STUDY.main:  # the extended grid runs on this task
        lines += [FIELD_METHODS, "", SECOND_TASK, ""]
    out.write_text("\n".join(lines))


def _seed_counts(study: Study) -> str:
    core = study.core_seeds or study.seeds
    if core == study.seeds:
        return f"{study.seeds} seeds a cell (the first of `sweep.SEEDS`: B-Pref's ten, then ten more)"
    return (
        f"{core} seeds for {' and '.join(study.core_methods)}, {study.seeds} for the others "
        "(the first of `sweep.SEEDS`: B-Pref's ten, then ten more)"
    )
