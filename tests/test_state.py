"""Each role's checkpoint is one typed, versioned state (`common/state.py`). A run's checkpoints
in the layout written before the states were typed (tests/data/checkpoint-v1, kept as that code
wrote them) still resume, both through the role's own reader and as a whole `--resume`; what
cannot be used is refused with a message that says why."""

import shutil
from pathlib import Path

import pytest

from zenpref.common.checkpoint import Checkpointer, CheckpointError
from zenpref.common.config import ExperimentConfig
from zenpref.common.memory_bus import Hub, MemoryBus
from zenpref.common.state import (
    STATE_VERSION,
    ActorState,
    LearnerState,
    OracleState,
    RewardState,
    from_saved,
    load_state,
    read_run_state,
    to_saved,
)
from zenpref.learner.service import open_learner
from zenpref.reward_service.label_store import LabelStore
from zenpref.runtime.artefacts.export import export_run
from zenpref.runtime.run.launcher import launch

FIXTURE = Path(__file__).parent / "data" / "checkpoint-v1"
KINDS = {"actor-0": ActorState, "learner": LearnerState, "reward": RewardState, "oracle": OracleState}


@pytest.fixture
def old_run(tmp_path) -> Path:
    run_dir = tmp_path / "run"
    shutil.copytree(FIXTURE, run_dir)
    return run_dir


def fixture_config() -> ExperimentConfig:
    return ExperimentConfig.from_json((FIXTURE / "config.json").read_text())


def test_each_role_reads_its_checkpoint_of_the_old_layout(old_run):
    cfg = fixture_config()
    for instance, kind in KINDS.items():
        state = load_state(Checkpointer(old_run, instance, cfg.to_json()), kind)
        assert isinstance(state, kind), instance
    learner = read_run_state(old_run, "learner", LearnerState)
    assert learner.done and learner.labels == 12 and learner.per_actor == {"actor-0": 1500}
    assert learner.core["counters"]["env_steps"] == 1500
    actor = read_run_state(old_run, "actor-0", ActorState)
    assert (actor.env_steps, actor.evals_done) == (1500, [750, 1500])
    assert read_run_state(old_run, "reward", RewardState).core["version"] == 1
    assert len(read_run_state(old_run, "oracle", OracleState).answered) == 12 + 100  # and the held-out pairs


def test_a_resumed_learner_goes_on_from_the_old_checkpoint(old_run):
    shell = open_learner(fixture_config(), MemoryBus(Hub(), "fixture", "learner", "learner"), old_run)
    assert shell.driver.done and shell.driver.labels == 12
    assert shell.driver.core.env_steps == 1500 and shell.driver.core.updates == 1000


@pytest.mark.processes
@pytest.mark.short_run
def test_the_old_run_resumes_as_a_whole_and_exports(old_run, tmp_path):
    result = launch(fixture_config(), old_run, resume=True, timeout_s=120)
    assert result.finished and result.resumed
    assert result.env_steps == 1500
    assert LabelStore(old_run / "labels.sqlite").count() == (12, 0)  # every label acknowledged, kept
    assert all(code == 0 for code in result.exit_codes.values()), result.exit_codes
    exported = export_run(old_run, tmp_path / "export")
    assert exported.policy_version > 0 and exported.reward_version == 1


def test_a_state_is_written_and_read_back_whole(tmp_path):
    state = ActorState(env_steps=7, episodes_done=1, evals_done=[5])
    saved = to_saved(state)
    assert saved["role"] == "actor" and saved["version"] == STATE_VERSION
    assert from_saved(saved, ActorState, "here") == state


def test_what_cannot_be_used_is_refused_with_the_reason(old_run):
    saved = to_saved(ActorState(1, 0, []))
    with pytest.raises(CheckpointError, match="newer than this zenpref reads"):
        from_saved(saved | {"version": STATE_VERSION + 1}, ActorState, "ckpt")
    with pytest.raises(CheckpointError, match="the actor's state, not the learner's"):
        from_saved(saved, LearnerState, "ckpt")
    with pytest.raises(CheckpointError, match="lacks core, answered, tracker"):
        from_saved({"env_steps": 1}, OracleState, "ckpt")  # an old file of another role
    other = fixture_config().to_json().replace('"seed": ', '"seed": 1', 1)
    with pytest.raises(CheckpointError, match="another config"):
        load_state(Checkpointer(old_run, "learner", other), LearnerState)
