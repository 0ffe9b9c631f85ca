"""Live viewing: the Rerun viewers a recording is streamed to over gRPC, besides (or instead of) its .rrd file.

`--spawn` starts a viewer (or reuses the one already listening on the port, as `rerun.spawn` does) and
`--connect URL` streams to a running viewer or gRPC proxy (`rerun --serve-grpc`). `check_live_target`
validates both before any work is done, so a typo or a viewer that is not running costs nothing. Free of
any rerun import (the fuse command loads rerun only in its .rrd writer process).
"""

from __future__ import annotations

import os
import shutil
import socket
import sys
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from toolkit.errors import ConfigError

DEFAULT_PORT = 9876  # rerun's default viewer port
DEFAULT_URL = f"rerun+http://127.0.0.1:{DEFAULT_PORT}/proxy"
SCHEME_PORTS = {"rerun": 443, "rerun+http": 80, "rerun+https": 443}  # rerun:// is TLS, like rerun+https://


@dataclass(frozen=True)
class LiveTarget:
    """Where a recording streams live: a viewer to spawn on `spawn_port` and/or a gRPC URL to connect to."""

    spawn: bool = False
    spawn_port: int = DEFAULT_PORT
    connect_url: str | None = None

    @property
    def active(self) -> bool:
        return self.spawn or self.connect_url is not None

    def urls(self) -> tuple[str, ...]:
        """The gRPC URLs streamed to, once each (a spawned viewer's first)."""
        urls = [spawn_url(self.spawn_port)] if self.spawn else []
        if self.connect_url is not None and _endpoint(self.connect_url) not in map(_endpoint, urls):
            urls.append(self.connect_url)
        return tuple(urls)


def spawn_url(port: int) -> str:
    """The proxy URL of the viewer `--spawn` starts on `port` (it listens on loopback)."""
    return f"rerun+http://127.0.0.1:{port}/proxy"


def parse_viewer_url(url: str) -> tuple[str, int]:
    """(host, port) of a Rerun gRPC proxy URL (`rerun+http://HOST:PORT/proxy`); ConfigError naming what is wrong."""
    parts = urlsplit(url)
    scheme = parts.scheme.lower()
    if scheme not in SCHEME_PORTS:
        raise ConfigError(
            f"--connect {url}: the URL must start with rerun+http://, rerun+https:// or rerun:// (e.g. {DEFAULT_URL})"
        )
    if parts.path.rstrip("/") != "/proxy":
        raise ConfigError(f"--connect {url}: the URL's path must be /proxy (e.g. {DEFAULT_URL})")
    try:
        port = parts.port
    except ValueError:
        raise ConfigError(f"--connect {url}: the port is not a number from 0 to 65535") from None
    if not parts.hostname:
        raise ConfigError(f"--connect {url}: the URL names no host (e.g. {DEFAULT_URL})")
    return parts.hostname, port if port is not None else SCHEME_PORTS[scheme]


def _endpoint(url: str) -> tuple[str, int]:
    host, port = parse_viewer_url(url)
    return ("127.0.0.1" if host in ("localhost", "::1") else host), port


def listening(host: str, port: int, timeout_s: float = 2.0) -> bool:
    """Something accepts TCP connections on host:port."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return True
    except OSError:
        return False


def viewer_executable() -> str | None:
    """The `rerun` executable `--spawn` starts: on PATH, else beside this Python (a venv not activated)."""
    found = shutil.which("rerun")
    if found:
        return found
    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.is_file() and os.access(beside, os.X_OK) else None


def check_live_target(target: LiveTarget) -> None:
    """Fail now, with what to do, when a live target cannot work: a malformed URL, nothing listening at it, no
    viewer executable to spawn, or no display for a new viewer window (Linux)."""
    if target.connect_url is not None:
        host, port = parse_viewer_url(target.connect_url)
        if not listening(host, port):
            raise ConfigError(
                f"--connect {target.connect_url}: no viewer or gRPC proxy is listening at {host}:{port} "
                "(start one with `rerun` or `rerun --serve-grpc`, or use --spawn)"
            )
    if not target.spawn:
        return
    if not 0 < target.spawn_port < 65536:
        raise ConfigError(f"--spawn-port {target.spawn_port}: give a port from 1 to 65535")
    if listening("127.0.0.1", target.spawn_port, timeout_s=0.5):
        return  # a viewer runs there already: spawn streams to it (rerun.spawn's behaviour)
    if viewer_executable() is None:
        raise ConfigError("--spawn: no `rerun` executable on PATH (it comes with rerun-sdk: pip install rerun-sdk)")
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ConfigError(
            "--spawn: no display to open a viewer on (DISPLAY and WAYLAND_DISPLAY are unset); on a headless "
            "machine run `rerun --serve-grpc` and pass --connect, or write the recording with --record"
        )
