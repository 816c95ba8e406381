"""Property test of the MQTT side of `cofuse ingest-espresense` (issue 9): whatever topic and
payload a broker delivers, DeviceReportTranslator gives a reading of a known device by a known
node within [-120, 0) dBm, or None with the drop counted — never an exception — and the readings
make valid RssBatch messages.

1000 examples (the `ci` hypothesis profile, tests/unit/conftest.py).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from cofuse.services.ingest_espresense.translate import (
    DROP_REASONS,
    DeviceReportTranslator,
    batches,
)
from cofuse.shared.messages import RssBatch, decode, encode
from cofuse.shared.service import Counters
from cofuse.shared.site import load_site
from hypothesis import given
from hypothesis import strategies as st

SITE = load_site(Path(__file__).resolve().parents[2] / "configs" / "site-espresense.toml")
NODE_IDS = sorted(rn.espresense_id or rn.name for rn in SITE.reference_nodes)
DEVICE_IDS = sorted(mn.espresense_id or mn.name for mn in SITE.mobile_nodes)

LEVEL = st.sampled_from(NODE_IDS + DEVICE_IDS + ["", "+", "#", "x/y", "\u00e9"]) | st.text(max_size=4)
# Reports of the site's devices by its nodes, and topics of every other shape.
TOPICS = st.one_of(
    st.builds("espresense/devices/{}/{}".format, st.sampled_from(DEVICE_IDS),
              st.sampled_from(NODE_IDS)),
    st.builds(lambda head, device, node, tail: f"{head}/{device}/{node}{tail}",
              st.sampled_from(["espresense/devices", "espresense/rooms", "devices", ""]),
              LEVEL, LEVEL, st.sampled_from(["", "/q", "/"])))
# An `rssi` as ESPresense sends it, and of every other JSON type and edge.
RSSI = st.one_of(st.floats(-130.0, 10.0), st.floats(), st.integers(-(1 << 70), 1 << 70),
                 st.sampled_from(["-60", None, True, [], {}, -120, -120.0001, 0, -0.0, -1e-300]))
REPORTS = st.fixed_dictionaries({"rssi": RSSI}, optional={
    "id": st.text(max_size=4), "distance": st.floats(), "rssi@1m": RSSI}) | st.dictionaries(
    st.sampled_from(["rssi", "mac", ""]), RSSI, max_size=2)
PAYLOADS = st.one_of(
    REPORTS.map(lambda report: json.dumps(report).encode()),  # NaN and Infinity as Python writes
    st.sampled_from([b"", b"nan", b"[]", b"null", b'{"rssi": 1' + b"0" * 5000 + b"}",
                     b'{"rssi": ' + b"[" * 3000 + b"]" * 3000 + b"}", b"\xff\xfe{}",
                     b'{"rssi": -60, "rssi": "x"}']),
    st.binary(max_size=40))


@given(messages=st.lists(st.tuples(TOPICS, PAYLOADS), min_size=1, max_size=4))
def test_any_mqtt_message_is_a_reading_or_a_counted_drop(messages):
    counters = Counters()
    translator = DeviceReportTranslator(SITE, counters)
    readings = []
    for topic, payload in messages:
        reading = translator.translate(topic, payload, 7)
        if reading is None:
            continue
        assert reading.rn in SITE.rn_names and reading.node in SITE.mn_names
        assert math.isfinite(reading.rss_dbm) and -120.0 <= reading.rss_dbm < 0.0
        readings.append(reading)
    dropped = sum(counters[reason] for reason in DROP_REASONS)
    assert dropped + len(readings) == len(messages)
    for message in batches(readings, "bridge"):
        assert decode(RssBatch, encode(message)) == message
