"""A real MQTT broker as its own process and simulated ESPresense nodes, for the tests of
`cofuse ingest-espresense`.

- `MqttBroker(workdir, port)` — amqtt (a test dependency) on 127.0.0.1:`port`, anonymous, started
  with `amqtt -c broker.yaml`; `.kill()` (SIGKILL, by PID) and `.start()` again on the same port.
- `EspresenseNodes(...)` — ESPresense nodes at known positions hearing one device that walks a
  known path: each node reports on its own rate and clock jitter (1-3 Hz), the RSS drawn from a
  log-distance model plus Gaussian noise, published with paho-mqtt as the firmware does
  (`espresense/devices/{device_id}/{node_id}`, the JSON object of BleFingerprint::fill(): mac,
  id, name, rssi@1m, rssi with two decimals, rxAdj, rssiVar, distance, var, int). Runs on a
  thread in real time; every report sent is kept in `.sent` with its wall-clock time, and
  `truth(t_ns)` is where the device was at any wall-clock time.
"""

from __future__ import annotations

import heapq
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import paho.mqtt.client as mqtt

from .conftest import accepts, poll

AMQTT = Path(sys.executable).with_name("amqtt")
BROKER_START_S = 30.0  # amqtt imports in a second or two, longer on a loaded 2-core machine


class MqttBroker:
    def __init__(self, workdir: Path, port: int) -> None:
        self.port = port
        self.url = f"mqtt://127.0.0.1:{port}"
        self._workdir = workdir
        self._config = workdir / "broker.yaml"
        self._config.write_text(
            "listeners:\n"
            "  default:\n"
            "    type: tcp\n"
            f"    bind: 127.0.0.1:{port}\n"
            "plugins:\n"
            "  amqtt.plugins.authentication.AnonymousAuthPlugin:\n"
            "    allow_anonymous: true\n")
        self.process: subprocess.Popen | None = None
        self._starts = 0

    def start(self) -> None:
        self._starts += 1
        log = self._workdir / f"broker-{self._starts}.log"
        with open(log, "wb") as out:
            self.process = subprocess.Popen([str(AMQTT), "-c", str(self._config)], stdout=out,
                                            stderr=subprocess.STDOUT)
        if not poll(lambda: accepts(self.port) or self.process.poll() is not None,
                    BROKER_START_S) or self.process.poll() is not None:
            raise RuntimeError(f"amqtt did not start on port {self.port}:\n{log.read_text()}")

    def kill(self) -> None:
        if self.process is not None and self.process.poll() is None:
            os.kill(self.process.pid, signal.SIGKILL)
            self.process.wait(10)


@dataclass(frozen=True)
class Node:
    node_id: str
    position: tuple[float, float]
    rate_hz: float


@dataclass(frozen=True)
class Sent:
    t_ns: int
    device_id: str
    node_id: str
    rssi: float


class Walk:
    """A closed polygon walked at constant speed, from `start_ns` on (wall clock)."""

    def __init__(self, corners: list[tuple[float, float]], speed: float, start_ns: int) -> None:
        self.corners = np.array(corners + corners[:1], dtype=float)
        self.legs = np.linalg.norm(np.diff(self.corners, axis=0), axis=1)
        self.speed = speed
        self.start_ns = start_ns

    def at(self, t_ns: int) -> np.ndarray:
        s = (max(t_ns - self.start_ns, 0) / 1e9 * self.speed) % self.legs.sum()
        for k, leg in enumerate(self.legs):
            if s <= leg:
                return self.corners[k] + (self.corners[k + 1] - self.corners[k]) * (s / leg)
            s -= leg
        return self.corners[-1]


class EspresenseNodes:
    """Simulated ESPresense nodes reporting `device_id` as it walks `walk`. `extra_devices`
    are other devices (a TV, a neighbour's phone) reported from a fixed spot; `start()` /
    `stop()` the publishing thread."""

    def __init__(self, broker_port: int, nodes: list[Node], device_id: str, walk: Walk, *,
                 rssi_1m: float = -59.0, exponent: float = 2.2, sigma: float = 3.0,
                 jitter: float = 0.2, seed: int = 1,
                 extra_devices: tuple[str, ...] = (), prefix: str = "espresense") -> None:
        self.nodes = nodes
        self.device_id = device_id
        self.walk = walk
        self.rssi_1m, self.exponent, self.sigma, self.jitter = rssi_1m, exponent, sigma, jitter
        self.extra_devices = extra_devices
        self.prefix = prefix
        self.sent: list[Sent] = []
        self._rng = np.random.default_rng(seed)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=f"sim-{seed}")
        # Back within a second of a restarted broker, like a real node's 3 s reconnect timer
        # but quicker, so that a test measures the bridge rather than the simulator.
        self.client.reconnect_delay_set(1, 1)
        self.connected = threading.Event()
        self.client.on_connect = lambda *_: self.connected.set()
        self.client.on_disconnect = lambda *_: self.connected.clear()
        self.client.connect_async("127.0.0.1", broker_port, keepalive=10)
        self.client.loop_start()

    def truth(self, t_ns: int) -> np.ndarray:
        return self.walk.at(t_ns)

    def rssi(self, node: Node, t_ns: int) -> float:
        d = max(float(np.linalg.norm(self.truth(t_ns) - np.array(node.position))), 0.1)
        return self.rssi_1m - 10 * self.exponent * math.log10(d) + self._rng.normal(0, self.sigma)

    def publish(self, device_id: str, node_id: str, rssi: float,
                t_ns: int | None = None) -> bool:
        """One report as the firmware writes it; True if the client had a connection."""
        t_ns = time.time_ns() if t_ns is None else t_ns
        rssi = round(min(max(rssi, -119.0), -1.0), 2)
        distance = 10 ** ((self.rssi_1m - rssi) / (10 * self.exponent))
        payload = {"mac": "5c:f3:70:0a:0b:0c", "id": device_id, "name": "walker",
                   "rssi@1m": int(self.rssi_1m), "rssi": rssi, "rxAdj": 0, "rssiVar": 2.1,
                   "distance": round(distance, 2), "var": 0.35, "int": 105}
        info = self.client.publish(f"{self.prefix}/devices/{device_id}/{node_id}",
                                   json.dumps(payload), qos=0)
        if info.rc != mqtt.MQTT_ERR_SUCCESS:
            return False
        with self._lock:
            self.sent.append(Sent(t_ns, device_id, node_id, rssi))
        return True

    def sent_snapshot(self) -> list[Sent]:
        with self._lock:
            return list(self.sent)

    def start(self) -> None:
        if not self.connected.wait(60):
            raise RuntimeError("the simulated nodes could not connect to the broker")
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(10)
        self.client.disconnect()
        self.client.loop_stop()

    def _run(self) -> None:
        # Each node's next report, on its own period with its own jitter (its own clock).
        now = time.monotonic()
        due = [(now + self._rng.uniform(0, 1 / n.rate_hz), k) for k, n in enumerate(self.nodes)]
        heapq.heapify(due)
        while not self._stop.is_set():
            when, k = heapq.heappop(due)
            if self._stop.wait(max(when - time.monotonic(), 0)):
                return
            node = self.nodes[k]
            t_ns = time.time_ns()
            self.publish(self.device_id, node.node_id, self.rssi(node, t_ns), t_ns)
            for other in self.extra_devices:
                self.publish(other, node.node_id, -85.0)
            period = 1 / node.rate_hz
            heapq.heappush(due, (when + period * (1 + self._rng.uniform(-self.jitter,
                                                                          self.jitter)), k))
