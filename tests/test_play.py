"""Watching: `zenpref play` replays a run's evaluation and records H.264 videos.

Each play runs in a child process, as a user's would: MuJoCo's GL backend is chosen once per
process, and this test process may have imported MuJoCo with rendering disabled.
"""

import re
import subprocess
import sys
from pathlib import Path

import imageio.v2 as imageio
import pytest
import torch

from tests.helpers import SMALL_NETS
from zenpref.common.measures.metrics import read_metrics
from zenpref.common.settings.presets import resolve
from zenpref.runtime.artefacts.export import export_initial, export_run
from zenpref.runtime.run.serial import run_serial

ZENPREF = str(Path(sys.executable).parent / "zenpref")


def play(*args):
    out = subprocess.run([ZENPREF, "play", *map(str, args)], capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    returns = [float(x) for x in re.findall(r"^episode \d+: return (\S+)", out.stdout, re.M)]
    return returns, out.stdout


def frames(path):
    reader = imageio.get_reader(str(path))
    try:
        return reader.count_frames(), reader.get_meta_data()
    finally:
        reader.close()


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory):
    """A tiny serial run (its one evaluation at its last step) and its export."""
    root = tmp_path_factory.mktemp("play")
    run_serial(resolve("smoke", "ours", ["schedule.total_env_steps=2000", *SMALL_NETS]), root / "run")
    (record,) = [r for r in read_metrics(root / "run" / "metrics.jsonl") if "eval/true_return" in r]
    return root / "run", export_run(root / "run", root / "model").out_dir, record["eval/true_return"]


def test_play_replays_the_runs_evaluation_from_the_run_and_from_the_export(pendulum):
    run_dir, model_dir, eval_return = pendulum
    # By default: the run's eval_episodes on actor-0's evaluation environments, whose first
    # episodes are those of the run's first evaluation (here its only one, at its last step).
    from_run, text = play(run_dir)
    assert len(from_run) == 5 and f"mean return {eval_return:.2f} over 5 episodes" in text
    from_export, _ = play(model_dir)
    assert from_export == from_run
    other_seed, _ = play(model_dir, "--episodes", 2, "--seed", 7)
    assert other_seed != from_run[:2]


def test_play_steps_the_episodes_together_as_the_evaluation_did_so_its_return_is_the_runs(pendulum):
    """In rounds of eval_episodes stepped together with one batched call (a batch's rows round
    otherwise than single rows), on one torch thread as `zenpref play` and the run's actor: the
    run's evaluation to the last bit. Fewer episodes keep a whole round's first ones."""
    from zenpref.runtime.artefacts.play import play as run_play

    _, model_dir, eval_return = pendulum
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        played, two, seven = (run_play(model_dir, n) for n in (None, 2, 7))
    finally:
        torch.set_num_threads(threads)
    assert played.mean_return == eval_return and len(played.episodes) == 5
    assert two.episodes == played.episodes[:2]
    assert seven.episodes[:5] == played.episodes and len(seven.episodes) == 7
    assert seven.episodes[5:] != played.episodes[:2]  # the next round: each environment's next episode


def test_pendulum_video_has_a_frame_per_step_and_changes_no_return(pendulum, tmp_path):
    pytest.importorskip("pygame", reason="Gym's classic-control renderer needs pygame")
    _, model_dir, _ = pendulum
    video = tmp_path / "pendulum.mp4"
    returns, text = play(model_dir, "--episodes", 2, "--video", video)
    count, info = frames(video)
    assert count == 2 * (200 + 1) and f"({count} frames at 30 fps" in text  # each reset and step
    assert info["codec"] == "h264" and info["size"] == (500, 500)
    assert returns == play(model_dir, "--episodes", 2)[0]


def test_dm_control_video_renders_offscreen_and_changes_no_return(tmp_path):
    """Walker has contacts: rendering from the played instance's own simulator (dm_control's
    reset_context clears the solver's warm start) changed its return (28.51 against 27.98 in a
    random-action episode); frames come from a second instance, so the episode is the same."""
    # An untrained policy is enough to watch; every 10th step keeps the software renderer quick.
    cfg = resolve("smoke", "ours", ["env.task=dmc:walker-walk"])
    model_dir = export_initial(cfg, tmp_path / "m").out_dir
    video = tmp_path / "cartpole.mp4"
    options = ["--frame-every", 10, "--width", 160, "--height", 120]
    returns, _ = play(model_dir, "--episodes", 1, "--video", video, *options)
    count, info = frames(video)
    assert count == 1 + 1000 // 10 and info["size"] == (160, 120) and info["codec"] == "h264"
    assert returns == play(model_dir, "--episodes", 1)[0]  # rendering leaves the physics alone
