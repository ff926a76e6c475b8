"""Checks on incoming trajectory chunks that need memory across messages: sequence numbers."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class SequenceTracker:
    """Per actor: chunks must come with increasing `seq` within an incarnation.

    A newer incarnation (the actor process restarted) starts counting afresh; chunks from an
    older incarnation, or with a seq already seen, are replays and are refused. Skipped
    numbers are counted as gaps (chunks lost on the way).
    """

    last: dict[str, tuple[int, int]] = field(default_factory=dict)
    gaps: int = 0
    replays: int = 0

    def accept(self, actor_id: str, incarnation: int, seq: int) -> bool:
        current = self.last.get(actor_id)
        if current is None or incarnation > current[0]:
            if seq > 0 and current is not None:
                self.gaps += seq
            self.last[actor_id] = (incarnation, seq)
            return True
        if incarnation < current[0] or seq <= current[1]:
            self.replays += 1
            return False
        self.gaps += seq - current[1] - 1
        self.last[actor_id] = (incarnation, seq)
        return True
