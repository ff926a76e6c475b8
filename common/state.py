"""Each role's checkpointed state: one typed, versioned dataclass a role, written by `to_saved`
and read by `from_saved`, and nowhere else.

A role's shell builds its state and its checkpointer writes it; resuming, `zenpref export`, the
Minari export, `zenpref labels export` and `reward fit` all read it through `from_saved` (or
`read_run_state`, which skips the check that a resumed run has the same config). So a change of
layout is made here once, with a new `STATE_VERSION` and what reading an older one means.

Versions:
1. the untyped dicts written before 2026-12-19 (no `version` key): the same fields as below, so
   they are read as they are (tests/data/checkpoint-v1 holds a run's four).
2. these dataclasses, with `role` and `version` in the file.

What a core keeps (`core`) is the core's own `state_dict`, versioned with the code of that core.
"""

from __future__ import annotations

import dataclasses
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import torch

from zenpref.common import checkpoint

STATE_VERSION = 2


@dataclass
class ActorState:
    """An actor's counters and the evaluations it has filed (never run again after a resume)."""

    env_steps: int
    episodes_done: int
    evals_done: list[int]


@dataclass
class LearnerState:
    core: dict[str, Any]  # LearnerCore.state_dict: SAC, the replay, counters
    labels: int  # behind the reward weights the learner holds
    done: bool
    per_actor: dict[str, int]  # env steps taken in from each actor
    tracker: dict[str, Any]  # the ingest's sequence numbers


@dataclass
class RewardState:
    core: dict[str, Any]  # RewardCore.state_dict: the ensemble, bank, schedule, open queries
    tracker: dict[str, Any]


@dataclass
class OracleState:
    core: dict[str, Any]  # the backend's truth and random streams
    answered: OrderedDict[str, Any] = field(default_factory=OrderedDict)  # query id -> Answer
    tracker: dict[str, Any] = field(default_factory=dict)


RoleState = ActorState | LearnerState | RewardState | OracleState
S = TypeVar("S", ActorState, LearnerState, RewardState, OracleState)
ROLE_OF: dict[type, str] = {
    ActorState: "actor",
    LearnerState: "learner",
    RewardState: "reward",
    OracleState: "oracle",
}


def to_saved(state: RoleState) -> dict[str, Any]:
    """What a checkpoint file holds of `state` (its fields as they are: no deep copy of a buffer)."""
    fields = {f.name: getattr(state, f.name) for f in dataclasses.fields(state)}
    return {"role": ROLE_OF[type(state)], "version": STATE_VERSION, **fields}


def from_saved(saved: dict[str, Any], kind: type[S], where: str | Path) -> S:
    """The `kind` state of a checkpoint's contents, or a CheckpointError that says why not."""
    role = ROLE_OF[kind]
    if not isinstance(saved, dict):
        raise checkpoint.CheckpointError(f"{where}: holds no role state")
    version = saved.get("version", 1)
    if not isinstance(version, int) or version > STATE_VERSION:
        raise checkpoint.CheckpointError(
            f"{where}: a {role} state of version {version}, newer than this zenpref reads "
            f"({STATE_VERSION}); resume it with the zenpref that wrote it"
        )
    if saved.get("role", role) != role:
        raise checkpoint.CheckpointError(f"{where}: the {saved['role']}'s state, not the {role}'s")
    names = [f.name for f in dataclasses.fields(kind)]
    if missing := [name for name in names if name not in saved]:
        raise checkpoint.CheckpointError(
            f"{where}: a {role} state of version {version} lacks {', '.join(missing)}: another "
            "role's checkpoint, or a damaged one; start the run in a new directory"
        )
    return kind(**{name: saved[name] for name in names})


def load_state(checkpoints: checkpoint.Checkpointer, kind: type[S]) -> S | None:
    """A resuming role's own state: its checkpoint, of this run's config, read as `kind`."""
    saved = checkpoints.load()
    return None if saved is None else from_saved(saved, kind, checkpoints.path or "checkpoint")


def read_run_state(run_dir: Path, instance: str, kind: type[S]) -> S | None:
    """A role's state in `run_dir`, without the config check that guards resuming (a tool that
    only reads it, such as `zenpref export`, reads a run of any config); None if none was saved."""
    path = checkpoint.checkpoint_path(run_dir, instance)
    if not path.exists():
        return None
    blob = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(blob, dict) or blob.get("format") != checkpoint.FORMAT:
        raise checkpoint.CheckpointError(f"{path}: not a zenpref checkpoint of format {checkpoint.FORMAT}")
    return from_saved(blob["state"], kind, path)
