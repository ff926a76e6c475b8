"""The one place that turns zenpref's bus settings into a `zenoh.Config`."""

from __future__ import annotations

import json
import socket
from dataclasses import dataclass

import zenoh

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

    def with_connect(self, *endpoints: str) -> BusSettings:
        return BusSettings(
            self.mode, tuple(endpoints), self.listen, self.multicast_scouting, self.config_file
        )


def zenoh_config(settings: BusSettings) -> zenoh.Config:
    if settings.mode not in MODES:
        raise ValueError(f"zenoh mode {settings.mode!r} not in {MODES}")
    conf = zenoh.Config.from_file(settings.config_file) if settings.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(settings.mode))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    if settings.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(settings.connect)))
    if settings.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    elif settings.mode == "peer":
        # A peer that does not say where to listen takes a random loopback port, so that
        # peers told of each other by gossip can link directly without leaving the host.
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
    return conf


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])
