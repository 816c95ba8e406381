"""A picture of a recording in the real Rerun viewer, rendered without a display.

Starts `rerun --headless` bound to 127.0.0.1 on a free port (it renders with whatever Vulkan
adapter there is; Mesa's lavapipe software rasterizer — Debian's mesa-vulkan-drivers and
libvulkan1 — is enough), opens the recording, moves the time cursor to its end so every trail and
plot is complete, waits for the viewer's start-up notifications to fade, saves the screenshot and
stops the viewer; the PNG is then stored with a 256-colour palette. This is how docs/rerun-demo.png is made:

  cofuse up --scenario paper-2d --formations 2 --duration 30 --rerun-save out/demo.rrd
  cofuse viz --screenshot out/demo.rrd docs/rerun-demo.png
"""

from __future__ import annotations

import logging
import re
import socket
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

from cofuse.services.viz.scene import TIMELINE
from cofuse.services.viz.sinks import (
    LOCALHOST,
    STOP_TIMEOUT_S,
    proxy_url,
    rerun_executable,
)

log = logging.getLogger("cofuse.viz")

START_TIMEOUT_S = 30.0
NOTIFICATION_FADE_S = 8.0  # the viewer's toasts ("listening on ...") disappear after a few seconds
EXIT_FAILED = 1


@dataclass(frozen=True)
class ScreenshotConfig:
    recording: Path
    image: Path
    window_size: str = "1600x900"


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind((LOCALHOST, 0))
        return probe.getsockname()[1]


def render(config: ScreenshotConfig) -> int:
    from rerun.experimental import ViewerClient

    if not config.recording.is_file():
        log.error("no recording at %s", config.recording)
        return EXIT_FAILED
    if not re.fullmatch(r"\d+x\d+", config.window_size):
        log.error("--window-size must look like 1600x900, not %r", config.window_size)
        return EXIT_FAILED
    executable = rerun_executable()
    if executable is None:
        log.error("the Rerun viewer (`rerun`, from the rerun-sdk package) is not installed")
        return EXIT_FAILED
    port = _free_port()
    viewer = subprocess.Popen([executable, "--headless", "--bind", LOCALHOST, "--port", str(port),
                               "--window-size", config.window_size, "--hide-welcome-screen"],
                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                              stderr=subprocess.PIPE)
    try:
        client = _connect(ViewerClient, port, viewer)
        if client is None:
            stderr = viewer.stderr.read().decode(errors="replace") if viewer.poll() is not None else ""
            log.error("the headless viewer did not start (a Vulkan driver is needed, e.g. "
                      "Debian's mesa-vulkan-drivers): %s", stderr.strip()[-2000:])
            return EXIT_FAILED
        client.open([str(config.recording.resolve())])
        state = client.get_state()
        timeline = next((t for r in state.recordings for t in r.timelines if t.name == TIMELINE),
                        None)
        if timeline is not None and timeline.end is not None:
            client.set_time(TIMELINE, timestamp=timeline.end * 1e-9, play_state="paused")
        time.sleep(NOTIFICATION_FADE_S)
        config.image.parent.mkdir(parents=True, exist_ok=True)
        client.save_screenshot(str(config.image.resolve()))
        _compact(config.image)
    finally:
        _stop(viewer)
    log.info("wrote %s", config.image)
    return 0


def _connect(client_type, port: int, viewer: subprocess.Popen):
    """A client of the viewer once it answers, or None if it exits or does not start in time."""
    deadline = time.monotonic() + START_TIMEOUT_S
    while viewer.poll() is None and time.monotonic() < deadline:
        try:
            client = client_type.connect(proxy_url(port))
            client.get_state()
            return client
        except Exception:  # noqa: BLE001 - the viewer's server is not up yet: any failure means retry
            time.sleep(0.2)
    return None


def _compact(image: Path) -> None:
    """Rewrite the PNG with a 256-colour palette: the viewer's flat UI colours survive, and a
    1600×900 picture shrinks from about 500 KB to under 200 KB (small enough for the docs)."""
    from PIL import Image  # Pillow comes with matplotlib, one of cofuse's dependencies

    with Image.open(image) as picture:
        palette = picture.convert("RGB").quantize(256, method=Image.Quantize.MEDIANCUT)
    palette.save(image, optimize=True)


def _stop(viewer: subprocess.Popen) -> None:
    # The headless viewer does not react to SIGTERM; it is ours and holds nothing worth saving.
    if viewer.poll() is None:
        viewer.kill()
    viewer.wait(STOP_TIMEOUT_S)
