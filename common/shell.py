"""The one service shell every role runs in: the loop around a role's driver, with the bus,
heartbeats and checkpoints written once. A role's shell says only what one turn of its loop
does (take input, ask its driver, carry out the answer), what its heartbeat reports, and what
its checkpoint holds; the protocol's decisions are in the role's driver, not here."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from zenpref.common.bus import Bus, Every
from zenpref.common.checkpoint import Checkpointer

HEARTBEAT_S = 2.0


@dataclass(frozen=True)
class Report:
    """A heartbeat's metrics record, as a role's driver makes it: filed at the learner's count
    of env steps, with these fields."""

    env_steps: int
    labels: int
    fields: dict[str, Any]


class RoleShell:
    def __init__(self, bus: Bus, checkpoints: Checkpointer, checkpoint_every_s: float | None = None) -> None:
        self.bus, self.checkpoints = bus, checkpoints
        self.heartbeat_due = Every(HEARTBEAT_S)
        # Periodic checkpoints for roles whose state changes without a natural moment to save.
        self.checkpoint_due = Every(checkpoint_every_s) if checkpoint_every_s else None

    def serve(self) -> str:
        """Until the run is stopped (returns "") or the role's turn ends it (returns why)."""
        self.start()
        self.bus.ready()
        ended = ""
        while not self.bus.stop_requested and not (ended := self.turn()):
            if (
                self.checkpoint_due is not None
                and self.checkpoints.path is not None
                and self.checkpoint_due()
            ):
                self.checkpoint()
            if self.heartbeat_due() and (report := self.heartbeat()) is not None:
                self.bus.publish_metrics(*report)
        self.finish()
        if self.checkpoints.path is not None:
            self.checkpoint()
        return ended

    def checkpoint(self) -> None:
        self.checkpoints.save(self.state())

    # -- what a role says --------------------------------------------------------------------
    def start(self) -> None:
        """Before `ready`: what a (resumed) role publishes first."""

    def turn(self) -> str:
        """One turn of the loop; a non-empty reason ends the role."""
        raise NotImplementedError

    def heartbeat(self) -> tuple[int, int, dict] | None:
        """(env steps, labels, fields) of the periodic metrics record, or None for none now."""
        return None

    def state(self) -> dict:
        """What the role's checkpoint holds."""
        raise NotImplementedError

    def finish(self) -> None:
        """After the loop, before the last checkpoint."""
