"""Labels as a dataset: `zenpref labels export|import` (HDF5) and `zenpref reward fit`."""

from __future__ import annotations

import json
import shutil
import sqlite3
from pathlib import Path

import h5py
import numpy as np
import pytest

from tests.helpers import SMALL_NETS
from tests.helpers import zenpref_cli as zenpref
from zenpref.common.measures.metrics import read_metrics
from zenpref.common.persistence import state
from zenpref.common.persistence.checkpoint import fingerprint, state_path
from zenpref.common.protocol.types import Answer, Query, SegmentRef, Vote
from zenpref.common.settings.presets import resolve
from zenpref.reward_service import state as reward_state
from zenpref.reward_service.label_store import LabelStore
from zenpref.runtime.run.serial import run_serial

# `reward fit` may fall this far below the run's own held-out accuracy (see the test).
FIT_TOLERANCE = 0.1


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A small serial run: two feedback rounds of 20 labels and 100 held-out pairs (15 s)."""
    directory = tmp_path_factory.mktemp("run") / "run"
    cfg = resolve("smoke", "ours", ["schedule.total_env_steps=3000", "threads=1", *SMALL_NETS])
    run_serial(cfg, directory)
    return directory


@pytest.fixture(scope="module")
def exported(run_dir, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("file") / "labels.h5"
    code, out = zenpref("labels", "export", run_dir, path)
    assert code == 0, out
    return path


def content(path: Path) -> dict[str, object]:
    """Every dataset (dtype, shape, values) and every attribute of a file, by path."""
    found: dict[str, object] = {}
    with h5py.File(path, "r") as handle:
        found["/ attrs"] = {k: _plain(v) for k, v in handle.attrs.items()}

        def visit(name: str, item: h5py.HLObject) -> None:
            found[f"{name} attrs"] = {k: _plain(v) for k, v in item.attrs.items()}
            if isinstance(item, h5py.Dataset):
                values = item.asstr()[()] if h5py.check_string_dtype(item.dtype) else item[()]
                found[name] = (str(item.dtype), item.shape, np.asarray(values).tolist())

        handle.visititems(visit)
    return found


def _plain(value: object) -> object:
    return value.item() if isinstance(value, np.generic) else value


def assert_same_content(a: Path, b: Path) -> None:
    ca, cb = content(a), content(b)
    assert sorted(ca) == sorted(cb)
    for key in ca:
        # NaN (a skipped label) is equal to itself here: compare as JSON text.
        assert json.dumps(ca[key], sort_keys=True) == json.dumps(cb[key], sort_keys=True), key


def test_export_import_export_is_equal_in_content(run_dir, exported, tmp_path):
    assert state_path(run_dir, "reward").exists()  # serial mode leaves the bank
    code, out = zenpref("labels", "import", exported, tmp_path / "imported")
    assert code == 0, out
    code, out = zenpref("labels", "export", tmp_path / "imported", tmp_path / "again.h5")
    assert code == 0, out
    assert_same_content(exported, tmp_path / "again.h5")
    # The imported labels.sqlite is the run's, row for row (what a resumed run trains on).
    original, imported = (
        LabelStore(run_dir / "labels.sqlite"),
        LabelStore(tmp_path / "imported" / "labels.sqlite"),
    )
    for purpose in ("train", "heldout"):
        a, b = original.load(purpose), imported.load(purpose)
        assert (
            np.array_equal(a.sa0, b.sa0) and np.array_equal(a.sa1, b.sa1) and np.array_equal(a.label, b.label)
        )
        assert original.queried_refs(purpose) == imported.queried_refs(purpose)
    assert original.closed_rounds() == imported.closed_rounds() == 2
    original.close()
    imported.close()
    # Its reward checkpoint holds the bank, and no model trained on the labels yet: a resumed run
    # (`zenpref run --resume`) trains on them at its first turn.
    config = (tmp_path / "imported" / "config.json").read_text()
    imported_state = reward_state.read(tmp_path / "imported", config)
    ran = reward_state.read(run_dir, (run_dir / "config.json").read_text())
    assert [e.episode_id for e in imported_state.episodes()] == [e.episode_id for e in ran.episodes()]
    assert imported_state.core.untrained == imported_state.labels == 40 and imported_state.version == 0


def test_a_run_whose_config_json_an_older_zenpref_wrote_still_exports_its_bank(run_dir, exported, tmp_path):
    """config.json without a field added since, and the bank fingerprinted with that text (as the
    older run wrote it): export accepts the same fingerprints a resume does (checkpoint.py)."""
    older = tmp_path / "older"
    shutil.copytree(run_dir, older)
    text = json.loads((run_dir / "config.json").read_text())
    del text["oracle"]["human_undo"]  # as written before undo existed
    older_text = json.dumps(text, indent=2, sort_keys=True)
    (older / "config.json").write_text(older_text)
    path = state_path(older, "reward")
    saved = state.read(path, reward_state.RewardState, {fingerprint((run_dir / "config.json").read_text())})
    state.write(path, saved, fingerprint(older_text))
    code, out = zenpref("labels", "export", older, tmp_path / "older.h5")
    assert code == 0, out
    assert_same_content(exported, tmp_path / "older.h5")


def test_the_file_reads_with_h5py_alone_as_documented(run_dir, exported):
    with h5py.File(exported, "r") as f:
        assert f.attrs["format"] == "zenpref.preferences" and f.attrs["format_version"] == 1
        assert f.attrs["task"] == "gym:Pendulum-v1" and (f.attrs["obs_dim"], f.attrs["act_dim"]) == (3, 1)
        pairs = f["pairs"]
        n, h = len(pairs["label"]), int(f.attrs["segment_length"])
        assert pairs["first_obs"].shape == (n, h, 3) and pairs["second_action"].shape == (n, h, 1)
        assert sorted(set(pairs["purpose"].asstr()[()])) == ["heldout", "train"]
        lengths, obs = f["episodes/length"][()], f["episodes/obs"]
        assert lengths.sum() == obs.shape[0] and obs.shape[1] == 3
        first_id, first_obs = pairs["query_id"].asstr()[0], pairs["first_obs"][0]
        first_action = pairs["first_action"][0]
    db = sqlite3.connect(run_dir / "labels.sqlite")
    blob, dim = db.execute("SELECT first_sa, dim FROM labels WHERE query_id = ?", (first_id,)).fetchone()
    db.close()
    stored = np.frombuffer(blob, np.float32).reshape(h, dim)
    assert np.array_equal(stored, np.concatenate([first_obs, first_action], axis=1))


def test_votes_skips_soft_labels_and_unknown_steps_survive_the_round_trip(tmp_path):
    """What a scripted run never writes: people's votes, a soft label, a skip, no step."""
    run = tmp_path / "people"
    run.mkdir()
    (run / "config.json").write_text(resolve("smoke", "ours").to_json())
    store, rng = LabelStore(run / "labels.sqlite"), np.random.default_rng(0)
    answers = [
        (0.75, (Vote("human:ann", 1.0, 10.5), Vote("human:bob", 0.5, 11.25)), 1000),
        (None, (Vote("human:ann", None, 12.0),), None),  # skipped
        (0.0, (), 2000),
    ]
    for i, (label, votes, step) in enumerate(answers):
        query = Query(f"q{i}", i, SegmentRef("actor-0/0/0/1", i, 25), SegmentRef("actor-0/0/0/2", 3, 25))
        segments = rng.normal(size=(2, 25, 4)).astype(np.float32)
        teacher = "humans" if votes else "scripted:oracle"
        store.add(query, Answer(f"q{i}", label, teacher, 100.0 + i, votes), *segments, asked_at_step=step)
    store.close_round(0, 3)
    store.close()
    assert zenpref("labels", "export", run, tmp_path / "a.h5")[0] == 0
    assert zenpref("labels", "import", tmp_path / "a.h5", tmp_path / "back")[0] == 0
    assert zenpref("labels", "export", tmp_path / "back", tmp_path / "b.h5")[0] == 0
    assert_same_content(tmp_path / "a.h5", tmp_path / "b.h5")
    with h5py.File(tmp_path / "b.h5", "r") as f:
        assert "episodes" not in f  # no reward checkpoint here: no bank to export
        label, steps = f["pairs/label"][()], f["pairs/asked_at_step"][()]
        assert label[0] == 0.75 and np.isnan(label[1]) and steps.tolist() == [1000, -1, 2000]
        assert f["votes/labeller"].asstr()[()].tolist() == ["human:ann", "human:bob", "human:ann"]
        assert np.isnan(f["votes/label"][2]) and f["votes/answered_at"][1] == 11.25


def _corrupt(kind: str, good: Path, bad: Path) -> None:
    raw = good.read_bytes()
    if kind == "truncated":
        bad.write_bytes(raw[: len(raw) // 2])
        return
    if kind == "not hdf5":
        bad.write_bytes(b"query_id,label\nq1,0.5\n")
        return
    if kind == "empty":
        bad.write_bytes(b"")
        return
    bad.write_bytes(raw)
    with h5py.File(bad, "r+") as f:
        if kind == "missing dataset":
            del f["pairs/label"]
        elif kind == "wrong obs shape":
            obs = f["pairs/first_obs"][()]
            del f["pairs/first_obs"]
            f["pairs/first_obs"] = obs[..., :2]
        elif kind == "label out of range":
            f["pairs/label"][0] = 2.0
        elif kind == "vote on an unknown pair":
            del f["votes"]
            votes = f.create_group("votes")
            votes["query_id"] = np.array(["nobody"], dtype=h5py.string_dtype())
            votes["labeller"] = np.array(["human:x"], dtype=h5py.string_dtype())
            votes["label"], votes["answered_at"] = np.array([1.0]), np.array([1.0])
        elif kind == "episodes do not add up":
            lengths = f["episodes/length"]
            lengths[0] = lengths[0] + 1
        elif kind == "another format":
            f.attrs["format"] = "something.else"


@pytest.mark.parametrize(
    "kind",
    [
        "truncated",
        "not hdf5",
        "empty",
        "missing dataset",
        "wrong obs shape",
        "label out of range",
        "vote on an unknown pair",
        "episodes do not add up",
        "another format",
    ],
)
def test_a_malformed_or_truncated_file_is_a_clear_error_and_writes_nothing(kind, exported, tmp_path):
    bad = tmp_path / "bad.h5"
    _corrupt(kind, exported, bad)
    before = sorted(p.name for p in tmp_path.iterdir())
    for args, target in (
        (("labels", "import", bad, tmp_path / "run"), tmp_path / "run"),
        (("reward", "fit", "--labels", bad, "--out", tmp_path / "model"), tmp_path / "model"),
    ):
        code, out = zenpref(*args)
        assert code == 2, (kind, out)
        assert "bad.h5" in out and "Traceback" not in out, out
        assert not target.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # no half-written temp files either


def test_import_refuses_a_directory_in_use(exported, tmp_path):
    (tmp_path / "used").mkdir()
    (tmp_path / "used" / "config.json").write_text("{}")
    code, out = zenpref("labels", "import", exported, tmp_path / "used")
    assert code == 2 and "not an empty directory" in out
    assert [p.name for p in (tmp_path / "used").iterdir()] == ["config.json"]


def test_fit_reaches_the_runs_heldout_accuracy(run_dir, exported, tmp_path):
    """`reward fit --method ours` on the run's file, scored on the run's own 100 held-out pairs.

    The tolerance, 0.1: the fit is not the run's training replayed bit for bit (its own seed,
    and the bank as it was at the end rather than at each round), and the run's figure comes
    from 100 pairs, so its binomial standard error near 0.8 is 0.04; 0.1 is 2.5 of them. Measured
    on this run size: the run 0.76, the fit 0.76-0.80 over seeds 0-4 (docs/formats.md)."""
    records = read_metrics(run_dir / "metrics.jsonl")  # the trained models' records, not heartbeats
    heldout = [r["reward/heldout_accuracy"] for r in records if r.get("reward/heldout_accuracy") is not None]
    code, out = zenpref("reward", "fit", "--labels", exported, "--out", tmp_path / "model", "--json")
    assert code == 0, out
    report = json.loads(out.strip().splitlines()[-1])
    assert report["method"] == "ours" and report["rounds"] == 2 and report["episodes"] > 0
    assert report["heldout"] == 100 and report["split"] == 8 and report["labels"] == 32
    assert report["heldout_accuracy"] >= heldout[-1] - FIT_TOLERANCE, (report, heldout)
    assert 0.0 <= report["split_accuracy"] <= 1.0

    import zenpref as api  # the model loads as `zenpref export`'s do

    reward = api.load_reward(tmp_path / "model")
    values = reward(np.zeros((5, 3), np.float32), np.zeros((5, 1), np.float32))
    assert values.shape == (5,) and np.isfinite(values).all()


def test_fit_without_episodes_says_what_the_losses_need(run_dir, tmp_path):
    assert zenpref("labels", "export", run_dir, tmp_path / "bare.h5", "--no-episodes")[0] == 0
    code, out = zenpref("reward", "fit", "--labels", tmp_path / "bare.h5", "--out", tmp_path / "m")
    assert code == 2 and "unlabeled episodes" in out and not (tmp_path / "m").exists()
    code, out = zenpref(
        "reward", "fit", "--labels", tmp_path / "bare.h5", "--out", tmp_path / "m", "--method", "pebble"
    )
    assert code == 0 and (tmp_path / "m" / "reward.safetensors").exists(), out


def test_docs_describe_every_attribute_and_column():
    from zenpref.runtime.artefacts.label_file import ATTRS, SCHEMA

    text = (Path(__file__).parent.parent / "docs" / "formats.md").read_text()
    section = text[text.index("## Preference datasets") :]
    section = section[: section.find("\n## ", 1)] if "\n## " in section[1:] else section
    names = [*ATTRS, *(f"/{group}" for group in SCHEMA), *(c.name for cs in SCHEMA.values() for c in cs)]
    assert [name for name in names if f"`{name}`" not in section] == []
