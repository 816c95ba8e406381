"""The MQTT side of the ESPresense bridge: broker settings, a paho-mqtt subscription that
reconnects by itself, and the bounded inbox its callback feeds.

paho-mqtt runs the network loop on its own thread (`loop_start`); its callbacks only stamp the
receive time, check the size and queue the bytes, so a slow main loop can never stall the MQTT
connection (whose keepalive the broker enforces). The subscription is (re)made by the main loop
after every CONNACK, since a clean session, or a broker that was restarted, forgets it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from urllib.parse import unquote, urlsplit

import msgspec
import paho.mqtt.client as mqtt
from cofuse.services.ingest_espresense.translate import too_large
from cofuse.shared.service import Counters

log = logging.getLogger(__name__)

DEFAULT_URL = "mqtt://127.0.0.1:1883"
DEFAULT_PORT = 1883
KEEPALIVE_S = 10
"""A broker that vanishes without closing the connection (power cut, cable) is noticed after
about this long; a broker process that stops closes its sockets and is noticed at once."""
RECONNECT_MIN_S = 1
RECONNECT_MAX_S = 2
"""paho doubles its reconnect delay from the minimum up to the maximum; 2 s at most keeps the
bridge within a few seconds of a restarted broker without hammering one that is down."""


class MqttSettings(msgspec.Struct, frozen=True):
    host: str
    port: int = DEFAULT_PORT
    username: str | None = None
    password: str | None = None

    def __repr__(self) -> str:  # never print the password
        return f"MqttSettings(host={self.host!r}, port={self.port}, username={self.username!r})"

    @property
    def url(self) -> str:
        user = f"{self.username}@" if self.username else ""
        return f"mqtt://{user}{self.host}:{self.port}"


def parse_mqtt_url(value: str) -> MqttSettings:
    """`mqtt://[user[:password]@]host[:port]` (user and password percent-encoded), else
    ValueError saying what is wrong."""
    parts = urlsplit(value)
    if parts.scheme != "mqtt":
        raise ValueError(f"{value!r} is not an mqtt://host:port URL (TLS, mqtts://, is not "
                         "supported; run the bridge beside the broker or tunnel it)")
    try:
        port = parts.port or DEFAULT_PORT
    except ValueError:
        raise ValueError(f"{value!r}: the port must be a number in 1..65535") from None
    if not parts.hostname:
        raise ValueError(f"{value!r} names no host")
    if parts.path not in ("", "/") or parts.query or parts.fragment:
        raise ValueError(f"{value!r}: an MQTT URL has no path, query or fragment (the topic "
                         "prefix is --topic-prefix)")
    username = unquote(parts.username) if parts.username else None
    password = unquote(parts.password) if parts.password is not None else None
    return MqttSettings(host=parts.hostname, port=port, username=username, password=password)


class Inbox:
    """A FIFO between paho's network thread and the main loop, bounded both in messages and in
    payload bytes: when either bound is reached a new message is refused (the caller counts it)
    instead of growing without limit while the main loop or Zenoh is slow."""

    def __init__(self, max_items: int, max_bytes: int) -> None:
        self.max_items = max_items
        self.max_bytes = max_bytes
        self._items: deque[tuple[int, str, bytes]] = deque()
        self._bytes = 0
        self._ready = threading.Condition()

    def offer(self, t_ns: int, topic: str, payload: bytes) -> bool:
        """Queue one message without blocking; False if the inbox is full."""
        size = len(payload) + len(topic)
        with self._ready:
            if len(self._items) >= self.max_items or self._bytes + size > self.max_bytes:
                return False
            self._items.append((t_ns, topic, payload))
            self._bytes += size
            self._ready.notify()
        return True

    def take(self, timeout: float, limit: int) -> list[tuple[int, str, bytes]]:
        """Up to `limit` messages, oldest first, waiting up to `timeout` s for the first."""
        with self._ready:
            if not self._items:
                self._ready.wait(timeout)
            out = []
            while self._items and len(out) < limit:
                t_ns, topic, payload = self._items.popleft()
                self._bytes -= len(payload) + len(topic)
                out.append((t_ns, topic, payload))
        return out


class MqttSubscription:
    """A paho-mqtt 2 client subscribed to `topic` (QoS 0, as ESPresense publishes), feeding
    `inbox`. paho reconnects by itself after any loss (RECONNECT_MIN_S doubling to
    RECONNECT_MAX_S, the first connection included, so the bridge may start before the broker);
    call `keep_subscribed()` from the main loop. Counters: `mqtt_connects`, `mqtt_disconnects`,
    `mqtt_refused`, `mqtt_messages`; drops `bad_topic`, `oversized_payload`, `inbox_full`.
    Use as a context manager."""

    def __init__(self, settings: MqttSettings, topic: str, inbox: Inbox, counters: Counters,
                 client_id: str) -> None:
        self.settings = settings
        self.topic = topic
        self.inbox = inbox
        self.counters = counters
        self._subscribe_due = threading.Event()
        self._closing = False
        self._refusals_logged: set[str] = set()
        self.client = mqtt.Client(mqtt.CallbackAPIVersion.VERSION2, client_id=client_id,
                                  clean_session=True)
        if settings.username is not None:
            self.client.username_pw_set(settings.username, settings.password)
        self.client.reconnect_delay_set(RECONNECT_MIN_S, RECONNECT_MAX_S)
        self.client.on_connect = self._on_connect
        self.client.on_disconnect = self._on_disconnect
        self.client.on_message = self._on_message

    def __enter__(self) -> MqttSubscription:
        log.info("connecting to the MQTT broker %s", self.settings.url)
        # connect_async + loop_start: the loop thread makes the first attempt and retries it,
        # so an absent broker neither blocks nor ends the bridge.
        self.client.connect_async(self.settings.host, self.settings.port, KEEPALIVE_S)
        self.client.loop_start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self._closing = True
        self.client.disconnect()
        self.client.loop_stop()

    def keep_subscribed(self) -> None:
        """Subscribe after each (re)connection; call from the main loop."""
        if self._subscribe_due.is_set():
            self._subscribe_due.clear()
            result, _mid = self.client.subscribe(self.topic, qos=0)
            if result != mqtt.MQTT_ERR_SUCCESS:  # the connection dropped again meanwhile
                log.debug("subscribe failed (%s); retrying after the next connection", result)

    # paho callbacks (its network thread): counters, a flag, the inbox, nothing else.

    def _on_connect(self, _client, _userdata, _flags, reason_code, _properties) -> None:
        if reason_code.is_failure:
            self.counters.add("mqtt_refused")
            reason = str(reason_code)
            if reason not in self._refusals_logged:
                self._refusals_logged.add(reason)
                log.error("the MQTT broker %s refused the connection: %s; retrying",
                          self.settings.url, reason)
            return
        self.counters.add("mqtt_connects")
        log.info("connected to the MQTT broker %s; subscribing to %s", self.settings.url,
                 self.topic)
        self._subscribe_due.set()

    def _on_disconnect(self, _client, _userdata, _flags, reason_code, _properties) -> None:
        if self._closing:
            return
        self.counters.add("mqtt_disconnects")
        log.warning("lost the MQTT broker %s (%s); reconnecting", self.settings.url, reason_code)

    def _on_message(self, _client, _userdata, message: mqtt.MQTTMessage) -> None:
        t_ns = time.time_ns()  # ESPresense reports carry no time: the receive time is theirs
        self.counters.add("mqtt_messages")
        try:
            topic = message.topic
        except UnicodeDecodeError:
            self.counters.drop("bad_topic", "a topic that is not UTF-8")
            return
        payload = message.payload
        if too_large(payload):
            self.counters.drop("oversized_payload", f"{len(payload)} bytes on {topic}")
            return
        if not self.inbox.offer(t_ns, topic, payload):
            self.counters.drop("inbox_full", "the bridge is not keeping up with the broker")
