"""The paper's claims checked at each label budget of a study, with bootstrap intervals over
seeds of the final return (the paper's measure), and the plain-words summary of them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zenpref.runtime.study.analysis import Run, bootstrap_difference, normalized_auc

# (better, worse, relation). ">" is the paper's "outperforms"; ">=" is "matches or beats",
# which a bootstrap over five seeds can refute but not establish without a margin.
CLAIMS = (
    ("ours", "pebble", ">"),
    ("triplet", "pebble", ">"),
    ("ad", "pebble", ">"),
    ("ours", "triplet", ">"),
    ("ours", "ad", ">"),
    ("ours", "surf", ">="),
)


@dataclass(frozen=True)
class Verdict:
    claim: str
    labels: int
    difference: dict  # bootstrap_difference of final returns
    auc_difference: dict  # the same of the mean return over training
    verdict: str


def judge(relation: str, low: float, high: float) -> str:
    if low > 0:
        return "holds"
    if high < 0:
        return "reversed" if relation == ">" else "fails"
    return "not resolved"


def compare(claim: str, relation: str, labels: int, better: list[Run], worse: list[Run]) -> Verdict:
    finals = bootstrap_difference(
        np.array([r.returns[-1] for r in better]), np.array([r.returns[-1] for r in worse])
    )
    aucs = bootstrap_difference(
        np.array([normalized_auc(r) for r in better]), np.array([normalized_auc(r) for r in worse])
    )
    return Verdict(claim, labels, finals, aucs, judge(relation, finals["ci_low"], finals["ci_high"]))


def verdicts(at: dict[int, dict[str, list[Run]]]) -> list[Verdict]:
    """`at[labels][method]` -> runs. Every claim at every budget where both sides ran, and
    ours at half the labels against pebble at the full budget where both budgets ran."""
    out = []
    for labels in sorted(at):
        groups = at[labels]
        for better, worse, relation in CLAIMS:
            if groups.get(better) and groups.get(worse):
                sign = ">" if relation == ">" else "≥"
                claim = f"{better} {sign} {worse}"
                out.append(compare(claim, relation, labels, groups[better], groups[worse]))
        half = labels // 2
        if labels % 2 == 0 and half in at and at[half].get("ours") and groups.get("pebble"):
            claim = f"ours at {half} labels ≥ pebble at {labels}"
            out.append(compare(claim, ">=", labels, at[half]["ours"], groups["pebble"]))
    return out


def holm(p_values: list[float]) -> list[float]:
    """Holm's step-down adjustment: each p-value corrected for the family it was tested in."""
    order = sorted(range(len(p_values)), key=lambda i: p_values[i])
    adjusted, running = [1.0] * len(p_values), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(p_values) - rank) * p_values[i]))
        adjusted[i] = running
    return adjusted


def table(found: list[Verdict]) -> list[str]:
    lines = [
        "| labels | claim | final return: difference (95 % CI) | P(better) | Welch p | Holm-adjusted p "
        "| mean over training: difference (95 % CI) | verdict |",
        "|---|---|---|---|---|---|---|---|",
    ]
    adjusted = holm([v.difference["welch_p"] for v in found])
    for v, p_adj in zip(found, adjusted, strict=True):
        d, a = v.difference, v.auc_difference
        lines.append(
            f"| {v.labels} | {v.claim} | {d['difference']:+.1f} ({d['ci_low']:+.1f}, {d['ci_high']:+.1f}) "
            f"| {d['p_greater']:.2f} | {d['welch_p']:.3f} | {p_adj:.2f} "
            f"| {a['difference']:+.1f} ({a['ci_low']:+.1f}, {a['ci_high']:+.1f}) | **{v.verdict}** |"
        )
    return lines


def plain_words(found: list[Verdict]) -> list[str]:
    """One sentence per budget: what holds, what does not, what could not be resolved."""
    if not found:
        return ["- No claim can be checked yet: no budget has both sides of one finished."]
    lines = []
    for labels in sorted({v.labels for v in found}):
        here = [v for v in found if v.labels == labels]
        parts = []
        for word in ("holds", "reversed", "fails", "not resolved"):
            claims = [v.claim for v in here if v.verdict == word]
            if claims:
                parts.append(f"{word}: {'; '.join(claims)}")
        lines.append(f"- **{labels} labels** — " + " — ".join(parts) + ".")
    held = sum(v.verdict == "holds" for v in found)
    against = sum(v.verdict in ("reversed", "fails") for v in found)
    lines.append(
        f"- Overall: of {len(found)} comparisons, {held} hold, {against} go the other way, "
        f"{len(found) - held - against} are not resolved."
    )
    adjusted = holm([v.difference["welch_p"] for v in found])
    survive = [v.claim + f" at {v.labels}" for v, p in zip(found, adjusted, strict=True) if p < 0.05]
    lines.append(
        f"- Tested together (Welch's t-test, Holm's correction over the {len(found)} comparisons), "
        + (f"these remain below 0.05: {'; '.join(survive)}." if survive else "none remains below 0.05.")
        + " The bootstrap interval over five seeds is narrower than a t-interval, so a single "
        "*holds* among many comparisons is weak evidence on its own."
    )
    return lines


def recovery_table(
    at: dict[int, dict[str, list[Run]]], better: str = "ours", worse: str = "pebble"
) -> list[str]:
    """How well each side's final reward model recovers the true reward, by budget: the
    mechanism the paper's claim rests on, shown beside it (not judged)."""
    lines = [
        f"| labels | measure | {better} | {worse} | difference (95 % bootstrap CI) |",
        "|---|---|---|---|---|",
    ]
    for labels in sorted(at):
        a_runs, b_runs = at[labels].get(better, []), at[labels].get(worse, [])
        if not a_runs or not b_runs:
            continue
        for attr, name in (("heldout_accuracy", "held-out accuracy"), ("spearman", "Spearman")):
            a = np.array([getattr(r, attr) for r in a_runs], float)
            b = np.array([getattr(r, attr) for r in b_runs], float)
            a, b = a[~np.isnan(a)], b[~np.isnan(b)]
            if len(a) < 2 or len(b) < 2:
                continue
            d = bootstrap_difference(a, b)
            lines.append(
                f"| {labels} | {name} | {a.mean():.3f} | {b.mean():.3f} "
                f"| {d['difference']:+.3f} ({d['ci_low']:+.3f}, {d['ci_high']:+.3f}) |"
            )
    return lines
