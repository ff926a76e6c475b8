"""Issue 37's reward diagnostics: the pure functions, the learner's per-version record and its
standardising remedy, and the evaluator's scoring of the learned reward on its own episodes."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from tests.helpers import experience
from tests.test_learner_core import learner, reward_arrays
from zenpref.actors.core import lockstep_episodes
from zenpref.actors.eval_reward import EvalRewardScorer
from zenpref.common.environments.envs import make_env
from zenpref.common.measures.metrics import read_metrics
from zenpref.common.measures.reward_diagnostics import (
    buffer_fields,
    episode_fields,
    standardiser,
    window_sums,
)
from zenpref.common.models.reward_model import RewardEnsemble
from zenpref.common.protocol.weights import WeightsError, module_arrays
from zenpref.common.settings.config import RewardConfig
from zenpref.study import diagnostics
from zenpref.study.analysis import Run, load_runs
from zenpref.study.report import report


def test_buffer_fields_measure_scale_drift_and_where_the_newest_states_fall():
    rng = np.random.default_rng(0)
    mean = rng.normal(2.0, 3.0, 1000)
    spread = np.arange(1000, dtype=float)  # the last hundred rows are the top tenth
    previous = 10 * mean - 4  # the same ranking on another scale: no drift of rank, any of scale
    fields = buffer_fields(
        mean, spread, previous, previous_std=float(mean.std() / 2), newest=np.arange(950, 1000)
    )
    assert fields["reward_scale_mean"] == pytest.approx(mean.mean())
    assert fields["reward_scale_std"] == pytest.approx(mean.std())
    assert fields["reward_drift_pearson"] == pytest.approx(1.0)
    assert fields["reward_drift_spearman"] == pytest.approx(1.0)
    assert fields["reward_drift_scale"] == pytest.approx(2.0)
    assert fields["reward_disagreement_newest_top_share"] == pytest.approx(1.0)
    oldest = buffer_fields(mean, spread, None, None, newest=np.arange(50))
    assert oldest["reward_disagreement_newest_top_share"] == 0.0
    assert "reward_drift_pearson" not in oldest and "reward_drift_scale" not in oldest  # a first version


def test_episode_fields_rank_steps_and_windows_against_the_true_reward():
    true = [np.arange(10.0), np.arange(10.0)[::-1]]
    learned = [2 * t + 1 for t in true]  # a perfect ranking on another scale
    spread = [np.full(10, 0.5), np.full(10, 1.5)]
    fields = episode_fields(learned, spread, true, window=4)
    assert fields["reward_spearman_step"] == pytest.approx(1.0)
    assert fields["reward_spearman_window"] == pytest.approx(1.0)
    assert fields["reward_windows"] == 4  # two whole 4-step windows an episode; the tails left out
    assert fields["learned_return"] == pytest.approx(2 * 45 + 10)
    assert fields["reward_disagreement"] == pytest.approx(1.0)
    flipped = episode_fields([-x for x in learned], spread, true, window=4)
    assert flipped["reward_spearman_step"] == pytest.approx(-1.0)
    assert list(window_sums(np.arange(10.0), 4)) == [6.0, 22.0]


def test_standardiser_gives_mean_zero_std_one_and_leaves_a_constant_reward_unscaled():
    x = np.array([1.0, 3.0, 5.0, 7.0])
    offset, scale = standardiser(x)
    assert np.mean((x - offset) / scale) == pytest.approx(0.0)
    assert np.std((x - offset) / scale) == pytest.approx(1.0)
    assert standardiser(np.full(5, 2.0)) == (2.0, 1.0)


def test_each_new_reward_version_leaves_its_diagnostics_and_labels_as_before():
    core = learner()
    core.observe(experience(length=200))
    core.set_reward_weights(reward_arrays(0), 1)
    first = core.diagnostics
    assert {"learner/reward_scale_std", "learner/reward_disagreement_newest_top_share"} <= set(first)
    assert "learner/reward_drift_spearman" not in first  # nothing came before it
    expected = core.reward_model.mean_reward(
        torch.from_numpy(core.buffer.obs[:200]), torch.from_numpy(core.buffer.action[:200])
    ).numpy()
    assert np.allclose(core.buffer.reward[:200, 0], expected, atol=1e-6)  # the raw labels, unchanged
    assert first["learner/reward_scale_std"] == pytest.approx(float(expected.std()), rel=1e-4)
    core.set_reward_weights(reward_arrays(1), 2)
    assert -1.0 <= core.diagnostics["learner/reward_drift_spearman"] <= 1.0
    assert core.diagnostics["learner/reward_drift_scale"] > 0


def test_the_standardising_remedy_labels_old_and_new_rows_on_one_scale():
    core = learner(reward_standardize=True)
    core.observe(experience(length=300))
    core.set_reward_weights(reward_arrays(0), 1)
    labels = core.buffer.reward[:300, 0]
    assert labels.mean() == pytest.approx(0.0, abs=1e-5) and labels.std() == pytest.approx(1.0, rel=1e-4)
    core.observe(experience(start=300, length=50, seed=3))
    raw = core.reward_model.mean_reward(
        torch.from_numpy(core.buffer.obs[300:350]), torch.from_numpy(core.buffer.action[300:350])
    ).numpy()
    assert np.allclose(
        core.buffer.reward[300:350, 0], (raw - core.reward_offset) / core.reward_scale, atol=1e-5
    )
    restored = learner(reward_standardize=True)
    restored.restore(core.state())
    assert (restored.reward_offset, restored.reward_scale) == (core.reward_offset, core.reward_scale)


def test_the_evaluator_scores_the_newest_reward_on_the_episodes_it_played():
    env = make_env("dmc:cartpole-swingup", seed=0)
    seen: dict[int, list] = {0: []}
    played = lockstep_episodes([env], lambda obs: np.zeros((len(obs), 1), np.float32),
                               on_step=lambda i, o, a, r: seen[i].append((o, a, r)))  # fmt: skip
    assert len(seen[0]) == played[0].steps
    assert sum(r for *_, r in seen[0]) == pytest.approx(played[0].ret)
    cfg = RewardConfig(members=3, hidden=16, depth=2, segment=50)
    spec = env.spec
    scorer = EvalRewardScorer(spec.obs_dim, spec.act_dim, cfg)
    sa = np.stack([np.concatenate([o, a]) for o, a, _ in seen[0]]).astype(np.float32)
    episode = [(sa, np.array([r for *_, r in seen[0]]))]
    assert scorer.fields(episode) == {}  # no reward model yet
    torch.manual_seed(0)
    model = RewardEnsemble(spec.obs_dim, spec.act_dim, members=3, hidden=16, depth=2)
    scorer.take(module_arrays(model), 3)
    fields = scorer.fields(episode)
    assert fields["eval/reward_version_scored"] == 3
    assert fields["eval/reward_windows"] == played[0].steps // 50
    learned = model(torch.from_numpy(sa)).mean(0).detach().numpy()
    assert fields["eval/learned_return"] == pytest.approx(float(learned.sum()), rel=1e-4)
    with pytest.raises(WeightsError):
        scorer.take({"nope": np.zeros(1, np.float32)}, 4)
    env.close()


def test_the_summary_reads_versions_and_evaluations_from_metrics(tmp_path):
    records = [
        {"role": "learner", "env_steps": 10, "reward_version": 1, "learner/reward_scale_std": 0.2,
         "learner/reward_disagreement_mean": 0.1, "learner/reward_disagreement_newest_top_share": 0.3},
        {"role": "learner", "env_steps": 20, "reward_version": 2, "learner/reward_scale_std": 0.4,
         "learner/reward_disagreement_mean": 0.2, "learner/reward_disagreement_newest_top_share": 0.1,
         "learner/reward_drift_spearman": 0.8, "learner/reward_drift_scale": 2.0},
        {"role": "actor", "env_steps": 30, "eval/true_return": 1.0, "eval/reward_version_scored": 2,
         "eval/reward_spearman_step": 0.5, "eval/reward_spearman_window": 0.7,
         "eval/reward_disagreement": 0.3},
    ]  # fmt: skip
    (tmp_path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    got = diagnostics.summary(tmp_path)
    assert got["scale_std_last"] == 0.4 and got["drift_spearman_mean"] == 0.8
    assert got["newest_top_share_mean"] == pytest.approx(0.2)
    assert got["eval_spearman_window"] == 0.7 and got["eval_disagreement_ratio"] == pytest.approx(1.5)
    assert diagnostics.table({"ours": [tmp_path]})[0].startswith("## Reward diagnostics")


def _run(path, method, seed, window_rho):
    path.mkdir()
    records = [
        {"role": "learner", "env_steps": 10, "reward_version": 1, "learner/reward_scale_std": 0.1 * seed,
         "learner/reward_disagreement_mean": 0.1, "learner/reward_disagreement_newest_top_share": 0.1},
        {"role": "actor", "env_steps": 30, "eval/true_return": 1.0, "eval/reward_version_scored": 1,
         "eval/reward_spearman_step": 0.1, "eval/reward_spearman_window": window_rho,
         "eval/reward_disagreement": 0.2},
    ]  # fmt: skip
    (path / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in records))
    steps = np.array([30.0])
    return Run(
        path, method, "smoke", seed, "dmc:cartpole-swingup", "bpref", steps, steps, steps, steps, spearman=0.5
    )


def test_a_study_page_shows_the_diagnostics_of_ours_and_pebble_and_its_records_keep_them(tmp_path):
    ours = [_run(tmp_path / f"o{s}", "ours", s, 0.2 + 0.01 * s) for s in (1, 2, 3)]
    pebble = [_run(tmp_path / f"p{s}", "pebble", s, 0.6 + 0.01 * s) for s in (1, 2, 3)]
    lines = diagnostics.section({20: {"ours": ours, "pebble": pebble}})
    window = next(line for line in lines if line.startswith("| 20 | per segment-length window"))
    assert "-0.400" in window  # ours 0.22 against pebble 0.62 on the eval windows
    kept = diagnostics.record_fields(ours[0])["diagnostics"]
    assert kept["eval_spearman_window"] == 0.21 and kept["eval_disagreement_ratio"] == 2.0
    # A committed record stands in with the figures it kept.
    stand_in = dataclasses.replace(ours[0], path=tmp_path / "absent", record={"diagnostics": kept})
    assert diagnostics.run_summary(stand_in)["eval_spearman_window"] == 0.21
    # Runs made before the diagnostics: no section, and records without the field.
    old = [dataclasses.replace(r, path=tmp_path / "absent") for r in ours]
    (tmp_path / "absent").mkdir()
    (tmp_path / "absent" / "metrics.jsonl").write_text("")
    assert diagnostics.section({20: {"ours": old, "pebble": old}}) == []
    assert diagnostics.record_fields(old[0]) == {}


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["serial", "distributed"])
def test_a_whole_run_files_every_reward_versions_diagnostics_and_scores_its_evaluations(
    mode, smoke_serial_run, smoke_distributed_run
):
    """In metrics.jsonl, as `zenpref report` reads them: one learner record per reward version
    (serial and distributed alike), and every evaluation after the first model scored on its own
    episodes against the true reward. Both runs as arguments, so that the test joins their xdist
    group and reads the runs made once (conftest.py)."""
    run = {"serial": smoke_serial_run, "distributed": smoke_distributed_run}[mode]
    records = read_metrics(run.run_dir / "metrics.jsonl")
    filed = diagnostics.versions(records)
    assert [r["reward_version"] for r in filed] == list(range(1, run.result.reward_version + 1))
    assert all(r["learner/reward_scale_std"] > 0 for r in filed)
    assert all(0.0 <= r["learner/reward_disagreement_newest_top_share"] <= 1.0 for r in filed)
    assert all(-1.0 <= r["learner/reward_drift_spearman"] <= 1.0 for r in filed[1:])
    scored = diagnostics.evaluations(records)
    evals = [r for r in records if r.get("eval/true_return") is not None]
    assert scored and len(scored) >= len(evals) - 1  # only an evaluation before the first model goes unscored
    assert all(-1.0 <= r["eval/reward_spearman_step"] <= 1.0 for r in scored)
    assert scored[-1]["eval/reward_version_scored"] >= 1
    page = report(load_runs([run.run_dir]), "zenpref report")
    assert "## Reward diagnostics (issue 37)" in page and "| ours |" in page.split("## Reward diagnostics")[1]
