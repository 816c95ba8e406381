"""Key expressions: builders, wildcards, parsing, chunk validation."""

import pytest
import zenoh
from cofuse.shared import keys


def test_builders_match_spec():
    assert keys.rss("lab", "cart1", "gw0") == "cofuse/lab/rss/cart1/gw0"
    assert keys.attitude("lab", "cart1", "mn1a") == "cofuse/lab/attitude/cart1/mn1a"
    assert keys.calibration_samples("lab", "gw0") == "cofuse/lab/calibration/samples/gw0"
    assert keys.calibration_model("lab") == "cofuse/lab/calibration/model"
    assert keys.estimate("lab", "cart1") == "cofuse/lab/estimate/cart1"
    assert keys.truth("lab", "cart1") == "cofuse/lab/truth/cart1"
    assert keys.alive("lab", "ingest", "gw0") == "cofuse/lab/alive/ingest/gw0"
    assert keys.health("lab", "ingest", "gw0") == "cofuse/lab/health/ingest/gw0"


def test_wildcard_subscriptions_include_concrete_keys():
    assert keys.rss("lab") == "cofuse/lab/rss/*/*"
    assert zenoh.KeyExpr(keys.rss("lab")).includes(keys.rss("lab", "cart1", "gw0"))
    assert zenoh.KeyExpr(keys.rss("lab", gateway="gw1")).includes(keys.rss("lab", "c", "gw1"))
    assert not zenoh.KeyExpr(keys.rss("lab", gateway="gw1")).includes(keys.rss("lab", "c", "gw0"))
    assert zenoh.KeyExpr(keys.health("*")).includes(keys.health("lab", "fuse", "a"))


@pytest.mark.parametrize("key, expected", [
    ("cofuse/lab/rss/cart1/gw0", keys.ParsedKey("rss", "lab", formation="cart1", gateway="gw0")),
    ("cofuse/lab/attitude/cart1/mn1a", keys.ParsedKey("attitude", "lab", formation="cart1", node="mn1a")),
    ("cofuse/lab/calibration/samples/gw0", keys.ParsedKey("calibration_samples", "lab", gateway="gw0")),
    ("cofuse/lab/calibration/model", keys.ParsedKey("calibration_model", "lab")),
    ("cofuse/lab/estimate/cart1", keys.ParsedKey("estimate", "lab", formation="cart1")),
    ("cofuse/lab/truth/cart1", keys.ParsedKey("truth", "lab", formation="cart1")),
    ("cofuse/lab/alive/ingest/gw0", keys.ParsedKey("alive", "lab", service="ingest", instance="gw0")),
    ("cofuse/lab/health/ingest/gw0", keys.ParsedKey("health", "lab", service="ingest", instance="gw0")),
])
def test_parse_inverts_builders(key, expected):
    assert keys.parse(key) == expected


@pytest.mark.parametrize("key", ["other/lab/rss/a/b", "cofuse/lab", "cofuse/lab/rss/a",
                                 "cofuse/lab/calibration/other", "cofuse/lab/rss/*/gw0",
                                 "cofuse/lab/estimate/a/b"])
def test_parse_rejects_non_cofuse_keys(key):
    with pytest.raises(keys.KeyExprError):
        keys.parse(key)


@pytest.mark.parametrize("bad", ["", "a/b", "a*", "**", "$x", "a#b", "what?", "two words"])
def test_bad_chunks_are_rejected(bad):
    with pytest.raises(keys.KeyExprError, match="formation"):
        keys.estimate("lab", bad)


def test_the_formation_of_an_rss_or_attitude_key_is_its_fourth_chunk():
    assert keys.formation_of(keys.rss("lab", "cart1", "gw0")) == "cart1"
    assert keys.formation_of(keys.attitude("lab", "cart-2", "mn2a")) == "cart-2"
    assert keys.formation_of(keys.rss("lab", "cart1", "gw0")) == \
        keys.parse(keys.rss("lab", "cart1", "gw0")).formation
