"""Where the labelling page is served, and the rule that keeps it on this machine by default."""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass


class WebError(ValueError):
    """An address or token setting the page cannot be served with."""


@dataclass(frozen=True)
class WebSettings:
    host: str = "127.0.0.1"
    port: int = 8080
    token: str | None = None
    public: bool = False  # an explicit yes to serving beyond loopback

    @classmethod
    def parse(cls, address: str, token: str | None, public: bool) -> WebSettings:
        host, sep, port = address.rpartition(":")
        if not sep or not port.isdigit() or not host:
            raise WebError(f"--http {address!r} is not HOST:PORT (e.g. 127.0.0.1:8080)")
        settings = cls(host.strip("[]"), int(port), token or None, public)
        settings.check()
        return settings

    @property
    def loopback(self) -> bool:
        if self.host == "localhost":
            return True
        try:
            return ipaddress.ip_address(self.host).is_loopback
        except ValueError:
            return False

    def check(self) -> None:
        if not 0 <= self.port <= 65535:
            raise WebError(f"port {self.port} is out of range")
        if self.loopback:
            return
        if not self.public:
            raise WebError(
                f"--http {self.host} is not a loopback address: serving the labelling page beyond this "
                "machine needs --http-public and a token (--http-token or ZENPREF_HTTP_TOKEN)"
            )
        if not self.token or len(self.token) < 16:
            raise WebError("serving beyond loopback needs a token of at least 16 characters")
