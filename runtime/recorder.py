"""The run directory's metrics: every record from the bus into metrics.jsonl and TensorBoard
(and, with `run --wandb`, a wandb run)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from zenpref.common.metrics import MetricsFile, read_metrics
from zenpref.runtime.wandb_sink import WandbSink

log = logging.getLogger("zenpref.recorder")


class Recorder:
    def __init__(self, run_dir: Path, sink: WandbSink | None = None, resume: bool = False) -> None:
        path = run_dir / "metrics.jsonl"
        self.latest: dict[str, dict[str, Any]] = {}  # by role instance
        self.evals: list[dict[str, Any]] = []
        if resume and path.exists():
            # The evaluations filed before the run was killed are never run again: without them
            # a run killed after its final evaluation would wait for that one for good.
            self.evals = [rec for rec in read_metrics(path) if rec.get("eval/true_return") is not None]
        self.file = MetricsFile(path)
        self.sink = sink
        self._tb = _tensorboard(run_dir / "tensorboard")

    def add(self, rec: dict[str, Any]) -> None:
        self.file.write(rec)
        if self.sink is not None:
            self.sink.write(rec)
        instance = str(rec.get("instance", rec["role"]))
        self.latest.setdefault(instance, {}).update(rec)
        if rec.get("eval/true_return") is not None:
            self.evals.append(rec)
        if self._tb is not None:
            step = int(rec["env_steps"])
            for key, value in rec.items():
                if "/" in key and isinstance(value, int | float) and not isinstance(value, bool):
                    self._tb.add_scalar(key, value, step)

    def value(self, instance: str, key: str, default: Any = None) -> Any:
        return self.latest.get(instance, {}).get(key, default)

    def close(self) -> None:
        self.file.close()
        if self.sink is not None:
            self.sink.close()
        if self._tb is not None:
            self._tb.close()


def _tensorboard(path: Path) -> Any:
    try:
        from tensorboardX import SummaryWriter
    except ImportError:
        log.info("tensorboardX not installed: no TensorBoard event files")
        return None
    return SummaryWriter(str(path), flush_secs=10)


class AnimationLog:
    """Animated GIFs as TensorBoard image summaries: what SummaryWriter.add_video writes, without
    the moviepy it needs only to make the GIF. In an event file of its own (`suffix`) beside the
    launcher's, as TensorBoard reads every file of a directory; made at the first GIF, so a
    process that never writes one leaves none."""

    def __init__(self, path: Path, suffix: str) -> None:
        self.path, self.suffix = path, suffix
        self._writer: Any = None

    def add(self, tag: str, gif: bytes, height: int, width: int, step: int) -> None:
        try:
            from tensorboardX import FileWriter
            from tensorboardX.proto.summary_pb2 import Summary
        except ImportError:
            log.info("tensorboardX not installed: %s not in TensorBoard", tag)
            return
        if self._writer is None:
            self._writer = FileWriter(str(self.path), filename_suffix=self.suffix)
        image = Summary.Image(height=height, width=width, colorspace=3, encoded_image_string=gif)
        self._writer.add_summary(Summary(value=[Summary.Value(tag=tag, image=image)]), step)
        self._writer.flush()  # one summary per evaluation: on disk at once, not at the next flush

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
