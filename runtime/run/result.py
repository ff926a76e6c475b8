"""What a run returns, whichever way it ran (serial or distributed)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path


@dataclass
class RunResult:
    run_dir: Path
    evals: list[dict] = field(default_factory=list)  # the evaluation records, as in metrics.jsonl
    env_steps: int = 0
    labels: int = 0
    updates: int = 0
    policy_version: int = 0
    reward_version: int = 0
    feedback_used: int = 0
    finished: bool = False
    wall_s: float = 0.0
    # Distributed runs only: who took part, who was restarted or given up on.
    joined: list[str] = field(default_factory=list)
    left: list[str] = field(default_factory=list)
    exit_codes: dict[str, int | None] = field(default_factory=dict)
    endpoint: str = ""
    restarts: dict[str, int] = field(default_factory=dict)
    gave_up: list[str] = field(default_factory=list)
    resumed: bool = False
    rejected: dict[str, int] = field(default_factory=dict)  # malformed messages the launcher refused

    @property
    def final_return(self) -> float:
        return float(self.evals[-1]["eval/true_return"]) if self.evals else float("nan")
