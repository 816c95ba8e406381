"""Where `cofuse viz` sends its recording: a file, a running viewer, a web viewer it serves, or a
native viewer it starts.

Every server this starts binds 127.0.0.1 only: the Rerun CLI listens on 0.0.0.0 unless told
otherwise, so viewers are started here as `rerun ... --bind 127.0.0.1` processes and the SDK
connects to them, rather than with `rr.spawn()`/`rr.serve_grpc()`, which cannot be told where to
bind.
"""

from __future__ import annotations

import importlib.util
import logging
import os
import shutil
import signal
import subprocess
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Literal

if TYPE_CHECKING:  # only annotations: `cofuse up` reads this module without loading Rerun
    import rerun as rr
    import rerun.blueprint as rrb

log = logging.getLogger("cofuse.viz")

LOCALHOST = "127.0.0.1"
DEFAULT_GRPC_PORT = 9876
DEFAULT_WEB_PORT = 9090
STOP_TIMEOUT_S = 3.0

RERUN_SCHEMES = ("rerun://", "rerun+http://", "rerun+https://")
"""The schemes of a Rerun viewer's URL (what `connect_grpc` accepts)."""

SinkKind = Literal["save", "connect", "serve", "spawn"]


class SinkError(RuntimeError):
    """A sink that cannot be opened here (no viewer installed, no display...)."""


@dataclass(frozen=True)
class Sink:
    kind: SinkKind
    target: str | None = None  # the file of "save", the URL of "connect"
    grpc_port: int = DEFAULT_GRPC_PORT
    web_port: int = DEFAULT_WEB_PORT


def rerun_executable() -> str | None:
    """The Rerun CLI/viewer binary: the one the rerun-sdk package ships (its `rerun_cli` module),
    else the first `rerun` on PATH.

    Not the `rerun` entry-point script beside this Python: that is a Python process that runs the
    binary as its child, so signalling it would leave the binary (and its open ports) behind."""
    spec = importlib.util.find_spec("rerun_cli")
    if spec is not None and spec.origin is not None:
        binary = Path(spec.origin).with_name("rerun")
        if binary.is_file() and os.access(binary, os.X_OK):
            return str(binary)
    return shutil.which("rerun")


def proxy_url(port: int) -> str:
    return f"rerun+http://{LOCALHOST}:{port}/proxy"


class ViewerProcess:
    """A `rerun` process this service started. `owned` ones are stopped with the service; a
    native viewer window is the user's and stays open after the logger exits."""

    def __init__(self, args: list[str], *, owned: bool) -> None:
        executable = rerun_executable()
        if executable is None:
            raise SinkError("the Rerun viewer (`rerun`, installed with the rerun-sdk package) "
                            "is not installed; use --save PATH or --connect URL instead")
        self.owned = owned
        self.process = subprocess.Popen([executable, *args], stdin=subprocess.DEVNULL,
                                        start_new_session=not owned)

    def stop(self) -> None:
        if not self.owned or self.process.poll() is not None:
            return
        self.process.send_signal(signal.SIGTERM)
        try:
            self.process.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(STOP_TIMEOUT_S)


def open_sink(recording: rr.RecordingStream, sink: Sink,
              default_blueprint: rrb.Blueprint) -> ViewerProcess | None:
    """Point `recording` at `sink` (call before logging anything); the viewer process it started,
    if any. Raises SinkError when the sink cannot be used here."""
    if sink.kind == "save":
        assert sink.target is not None
        Path(sink.target).parent.mkdir(parents=True, exist_ok=True)
        recording.save(sink.target, default_blueprint=default_blueprint)
        log.info("recording to %s", sink.target)
        return None
    if sink.kind == "connect":
        recording.connect_grpc(sink.target, default_blueprint=default_blueprint)
        log.info("streaming to the viewer at %s", sink.target or proxy_url(DEFAULT_GRPC_PORT))
        return None
    if sink.kind == "serve":
        viewer = ViewerProcess(["--serve-web", "--bind", LOCALHOST, "--port", str(sink.grpc_port),
                                "--web-viewer-port", str(sink.web_port)], owned=True)
        recording.connect_grpc(proxy_url(sink.grpc_port), default_blueprint=default_blueprint)
        print(f"cofuse viz: web viewer at http://{LOCALHOST}:{sink.web_port}/?url="
              f"{proxy_url(sink.grpc_port)}", flush=True)
        return viewer
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise SinkError("no sink given and no display to open the native Rerun viewer on "
                        "(neither DISPLAY nor WAYLAND_DISPLAY is set); use --save PATH, "
                        "--connect URL or --serve")
    viewer = ViewerProcess(["--bind", LOCALHOST, "--port", str(sink.grpc_port),
                            "--expect-data-soon"], owned=False)
    recording.connect_grpc(proxy_url(sink.grpc_port), default_blueprint=default_blueprint)
    log.info("started the native viewer (pid %d) on port %d", viewer.process.pid, sink.grpc_port)
    return viewer
