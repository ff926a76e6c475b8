"""The one place that turns zenpref's bus settings into a `zenoh.Config`."""

from __future__ import annotations

import json
import socket
from dataclasses import dataclass

import zenoh

from zenpref.common.security import Secure, zenoh_settings

MODES = ("peer", "client", "router")


@dataclass(frozen=True)
class BusSettings:
    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    """Off by default: zenpref roles find each other through explicit endpoints."""
    config_file: str | None = None
    """A Zenoh JSON5 config applied first (TLS, credentials, access control: see docs)."""
    shared_memory: bool = False
    """Zenoh's same-host shared-memory transport; off: it lost messages under load here."""
    secure: Secure | None = None
    """The secure profile (TLS, password, and on a router access control): common/security.py."""

    @property
    def scheme(self) -> str:
        return "tls" if self.secure is not None else "tcp"


def zenoh_config(settings: BusSettings) -> zenoh.Config:
    if settings.mode not in MODES:
        raise ValueError(f"zenoh mode {settings.mode!r} not in {MODES}")
    conf = zenoh.Config.from_file(settings.config_file) if settings.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    # Under BLOCK, Zenoh closes a link whose queue has not drained for this long (default 5 s)
    # and the messages in it are lost. A learner relabelling a million rows or a reward
    # service training a round can keep a consumer busy for longer than that; a minute.
    block = "transport/link/tx/queue/congestion_control/block/wait_before_close"
    conf.insert_json5(block, "60000000")  # microseconds
    # Off unless asked for: with 8 or 16 actors flooding one learner, Zenoh's shared-memory
    # optimisation lost chunks (229 and 1468 sequence gaps in `zenpref bench transport`)
    # once a sender's 16 MB pool was held by the receiver's queue; over TCP on loopback,
    # none were lost at about the same rate (docs/performance.md).
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(settings.shared_memory))
    if settings.secure is not None:
        for path, value in zenoh_settings(settings.secure, router=settings.mode == "router").items():
            conf.insert_json5(path, json.dumps(value))
    if settings.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    if settings.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    elif settings.mode == "peer":
        # A peer that does not say where to listen takes a random loopback port, so that
        # peers told of each other by gossip can link directly without leaving the host.
        conf.insert_json5("listen/endpoints", json.dumps([f"{settings.scheme}/127.0.0.1:0"]))
    return conf


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])
