"""Where a launcher's role processes come from: one forkserver, with torch and the role shells
imported in it once, forks each role and each restart.

Spawned, every role process paid its own import of torch and its shell before it did anything:
about 3 CPU-seconds and as many of wall time each, four or five times a run and once more for
every restart, which on two cores was a good part of a short run's cost. The forkserver is a
fresh interpreter (started as `spawn` starts one), not a fork of the launcher, so the launcher's
open Zenoh router session is never inherited (Zenoh sessions do not survive `fork()`); the
modules it preloads open no session and import no MuJoCo, so a human oracle still chooses its
GL backend before MuJoCo loads.

A forkserver is started by the first launch of a process and serves every later one, so it
holds the environment and working directory of that moment. A role therefore takes the
launcher's own, as they are when it starts (`RoleStart`), which is what `spawn` gave it.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import multiprocessing as mp
import os
from dataclasses import dataclass, field

# The role shells' modules, as `open_role` imports them; torch, numpy and Zenoh come with them.
# torch._dynamo too: torch.optim's first optimizer imports it (about 2 CPU-s) in every role that
# trains, though nothing here compiles.
PRELOAD = (
    "torch._dynamo",
    "zenpref.runtime.run.roles",
    "zenpref.common.service.bus",
    "zenpref.learner.service",
    "zenpref.reward_service.service",
    "zenpref.actors.service",
    "zenpref.oracle.service",
)


def role_context() -> mp.context.BaseContext:
    """The multiprocessing context a launcher starts its roles from."""
    context = mp.get_context("forkserver")
    context.set_forkserver_preload(list(PRELOAD))  # takes effect when the server first starts
    return context


@dataclass(frozen=True)
class RoleStart:
    """The launcher's environment and working directory when it started a role."""

    environ: dict[str, str] = field(default_factory=lambda: dict(os.environ))
    cwd: str = field(default_factory=os.getcwd)

    def apply(self) -> None:
        """Make them this process's, in place of the forkserver's."""
        os.environ.clear()
        os.environ.update(self.environ)
        os.chdir(self.cwd)


def name_process(name: str) -> None:
    """Show `name` (a role instance: learner, actor-0) as this process's name in top and ps
    (`ps -o comm`), where every forked role would otherwise read as the forkserver."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        libc.prctl(15, name.encode()[:15], 0, 0, 0)  # PR_SET_NAME: 15 bytes and a NUL
    except (OSError, AttributeError):  # not Linux, or no libc to call: the name is only cosmetic
        pass
