"""The one site schema: the live site file and a recording's site.toml load through the same
strict Site, each kind of mistake names the key (and the file, or the file and line), heights
and the outline work in both, and the library-written TOML gives back the same floats."""

import math
import struct
from pathlib import Path

import msgspec
import numpy as np
import pytest
from cofuse.shared.config import ConfigError
from cofuse.shared.recording.files import RecordingError
from cofuse.shared.recording.site_file import parse_site
from cofuse.shared.site import (
    Formation,
    MobileNode,
    ReferenceNode,
    Site,
    format_site,
    load_site,
    require_addresses,
    write_site,
)

CONFIGS = Path(__file__).resolve().parents[2] / "configs"

GOOD = """
site = "lab"
dim = 2
[[reference_nodes]]
name = "rn1"
address = 0x0101
position = [0.0, 0.0]
[[reference_nodes]]
name = "rn2"
address = 0x0102
position = [5.0, 0.0]
[[mobile_nodes]]
name = "mn1"
address = 0x0201
[[mobile_nodes]]
name = "mn2"
address = 0x0202
[[formations]]
name = "cart"
nodes = ["mn1", "mn2"]
body_offsets = [[0.0, 0.0], [0.0, -0.5]]
[[gateways]]
name = "gw0"
port = "loop://"
"""

# A recording's site as an importer writes it: no addresses, heights, an outline, provenance.
RECORDED = """
format_version = 1
site = "flat"
dim = 2
source = "a bench test"
licence = "CC0"
outline = [[0.0, 0.0], [6.0, 0.0], [6.0, 4.0], [0.0, 4.0]]
units = { angle = "deg" }

[[reference_nodes]]
name = "a1"
position = [0.0, 0.0]
height = 2.5

[[reference_nodes]]
name = "a2"
position = [6.0, 0.0]
height = 2.0

[[reference_nodes]]
name = "a3"
position = [3.0, 4.0]
height = 2.5

[[mobile_nodes]]
name = "tag"
height = 1.0

[[mobile_nodes]]
name = "tag2"
height = 1.5

[[formations]]
name = "robot"
nodes = ["tag", "tag2"]
body_offsets = [[0.0, 0.0], [0.5, 0.0]]
"""


def write(tmp_path, text, name="site.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_shipped_site_files_load():
    site = load_site(CONFIGS / "site.toml")
    assert site.dim == 2 and len(site.reference_nodes) == 10 and len(site.formations) >= 2
    assert [f.body_offsets[1] for f in site.formations] == [[0.0, -0.5]] * len(site.formations)
    site3 = load_site(CONFIGS / "site-3d.toml")
    assert site3.dim == 3 and len(site3.reference_nodes) == 8
    assert {tuple(rn.position) for rn in site3.reference_nodes} == {
        (x, y, z) for x in (0.0, 8.0) for y in (0.0, 8.0) for z in (0.0, 8.0)}


def test_the_example_site_with_heights_is_the_demo_corridor_with_heights_and_outline():
    demo = load_site(CONFIGS / "site.toml")
    site = load_site(CONFIGS / "site-heights.toml")
    assert site.has_heights and site.outline_vertices.shape == (4, 2)
    assert site.rn_positions.tolist() == demo.rn_positions.tolist()
    assert [f.body_offsets for f in site.formations] == [f.body_offsets for f in demo.formations]
    low, high = site.outline_vertices.min(axis=0), site.outline_vertices.max(axis=0)
    assert low.tolist() == [0.0, 0.0] and high.tolist() == [32.0, 5.0]  # paper-2d's bounds
    assert all(rn.address is not None for rn in site.reference_nodes)  # runs on the simulators


def test_live_lookups(tmp_path):
    site = load_site(write(tmp_path, GOOD))
    assert site.rn_by_address[0x0102].name == "rn2"
    assert site.mn_by_address[0x0202].name == "mn2"
    assert site.formation_of_node["mn2"].host == "mn1"
    assert site.gateway("gw0").port == "loop://"
    with pytest.raises(KeyError, match="gw9"):
        site.gateway("gw9")
    assert not site.has_heights and site.height_delta("cart") is None
    assert site.rn_distance(0, 1) == 5.0 and site.peer_distance("cart", 0, 1) == 0.5
    assert site.outline_vertices is None and site.node_heights("cart") is None


def test_a_recording_site_loads_as_a_live_site_file_and_the_other_way_round(tmp_path):
    live = load_site(write(tmp_path, RECORDED))
    assert live == parse_site(RECORDED)
    assert (live.source, live.licence, live.units.angle) == ("a bench test", "CC0", "deg")
    assert live.rn_by_address == {} and live.mn_by_address == {} and live.gateways == []
    assert parse_site(GOOD) == load_site(write(tmp_path, GOOD, "live.toml"))


def test_heights_give_slant_ranges_and_the_height_delta_of_each_link(tmp_path):
    site = load_site(write(tmp_path, RECORDED))
    assert site.rn_heights.tolist() == [2.5, 2.0, 2.5]
    assert site.mn_heights == {"tag": 1.0, "tag2": 1.5}
    assert site.node_heights("robot").tolist() == [1.0, 1.5]
    assert site.height_delta("robot").tolist() == [[-1.5, -1.0, -1.5], [-1.0, -0.5, -1.0]]
    assert site.link_distance(1, np.array([6.0, 4.0]), "tag") == pytest.approx(math.hypot(4, 1))
    assert site.rn_distance(0, 1) == pytest.approx(math.hypot(6.0, 0.5))
    assert site.peer_distance("robot", 1, 0) == pytest.approx(math.hypot(0.5, 0.5))
    assert site.outline_vertices.tolist() == [[0.0, 0.0], [6.0, 0.0], [6.0, 4.0], [0.0, 4.0]]


@pytest.mark.parametrize("old, new, fragments", [
    ('port = "loop://"', 'port = "loop://"\nbaud = 9600', ["unknown field `baud`", "$.gateways[0]"]),
    ('address = 0x0102', 'address = "0x0102"', ["Expected `int", "$.reference_nodes[1].address"]),
    ('position = [5.0, 0.0]\n', '\n', ["missing required field `position`", "$.reference_nodes[1]"]),
    ('address = 0x0202', 'address = 0x0101', ["$.mobile_nodes[1].address", "0x0101",
                                              "$.reference_nodes[0].address"]),
    ('position = [5.0, 0.0]', 'position = [5.0, 0.0, 1.0]', ["$.reference_nodes[1].position",
                                                             "3 coordinates"]),
    ('position = [5.0, 0.0]', 'position = [5.0, nan]', ["$.reference_nodes[1].position[1]",
                                                        "not a finite number"]),
    ('address = 0x0201', 'address = 0x10000', ["$.mobile_nodes[0].address"]),
    ('nodes = ["mn1", "mn2"]', 'nodes = ["mn1", "mn3"]', ["$.formations[0].nodes[1]", "mn3"]),
    ('[[0.0, 0.0], [0.0, -0.5]]', '[[0.1, 0.0], [0.0, -0.5]]', ["$.formations[0].body_offsets[0]"]),
    ('[[0.0, 0.0], [0.0, -0.5]]', '[[0.0, 0.0]]', ["$.formations[0].body_offsets", "1 offsets"]),
    ('name = "rn2"', 'name = "rn1"', ["$.reference_nodes[1].name", "already used"]),
    ('name = "rn2"', 'name = "rn/2"', ["$.reference_nodes[1].name"]),
    ('name = "cart"', 'name = "mn1"', ["$.formations[0].name", "also a node name"]),
    ('dim = 2', 'dim = 4', ["$.dim"]),
    ('dim = 2', 'dim = 2\nformat_version = 2', ["$.format_version", "version 1"]),
    ('dim = 2', 'dim = 2\nunits = { rss = "mW" }', ["$.units.rss"]),
    ('nodes = ["mn1", "mn2"]', 'nodes = ["mn1"]', ["$.formations[0].body_offsets"]),
    ('name = "rn1"', 'name = "rn1"\nheight = 2.0', ["$.reference_nodes[1].height", "give a height"]),
    ('dim = 2', 'dim = 2\noutline = [[0.0, 0.0], [1.0, 0.0]]', ["$.outline", "length >= 3"]),
    ('dim = 2', 'dim = 2\noutline = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0, 2.0]]',
     ["$.outline[2]", "length <= 2"]),
    ('dim = 2', 'dim = 2\noutline = [[0.0, 0.0], [1.0, 0.0], [1.0, inf]]',
     ["$.outline[2][1]", "not a finite number"]),
    ('name = "mn2"\naddress = 0x0202', 'name = "mn2"\nespresense_id = "mn1"',
     ["$.mobile_nodes[1].espresense_id", "'mn1'", "$.mobile_nodes[0].name"]),
    ('name = "rn1"', 'name = "rn1"\nespresense_id = "espresense/rn1"',
     ["$.reference_nodes[0].espresense_id"]),
])
def test_mistakes_name_file_and_key(tmp_path, old, new, fragments):
    assert old in GOOD
    path = write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(ConfigError) as info:
        load_site(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ")
    for fragment in fragments:
        assert fragment in message


@pytest.mark.parametrize("old, new, key", [
    ("height = 1.5", "height = inf", "`$.mobile_nodes[1].height` is inf, not a finite number"),
    ("height = 1.5\n", "\n", "`$.mobile_nodes[1].height` is missing"),
    ("dim = 2", "dim = 3", "`$.reference_nodes[0].position` has 2 coordinates"),
])
def test_height_mistakes_in_the_live_loader(tmp_path, old, new, key):
    path = write(tmp_path, RECORDED.replace(old, new, 1))
    with pytest.raises(ConfigError) as info:
        load_site(path)
    assert str(info.value).startswith(f"{path}: ") and key in str(info.value)


def test_heights_are_only_for_2d_sites(tmp_path):
    text = RECORDED.replace("dim = 2", "dim = 3").replace("outline = [[0.0, 0.0], [6.0, 0.0], "
                                                          "[6.0, 4.0], [0.0, 4.0]]\n", "")
    for old in ("[0.0, 0.0]\nheight", "[6.0, 0.0]\nheight", "[3.0, 4.0]\nheight"):
        text = text.replace(old, old.replace("]", ", 0.0]"))
    text = text.replace("[[0.0, 0.0], [0.5, 0.0]]", "[[0.0, 0.0, 0.0], [0.5, 0.0, 0.0]]")
    with pytest.raises(ConfigError, match=r"`\$\.reference_nodes\[0\]\.height` is only for 2D"):
        load_site(write(tmp_path, text))


@pytest.mark.parametrize("old, new, at, fragment", [
    ("height = 2.0", 'height = "high"', 'height = "high"', "$.reference_nodes[1].height"),
    ('name = "tag2"\nheight = 1.5', 'name = "tag2"', '[[mobile_nodes]]\nname = "tag2"',
     "$.mobile_nodes[1].height"),
    ('nodes = ["tag", "tag2"]', 'nodes = ["tag", "tag3"]', "nodes =", "$.formations[0].nodes[1]"),
    ('licence = "CC0"', "licence = 4", "licence =", "$.licence"),
])
def test_the_recording_loader_names_file_line_and_key(old, new, at, fragment):
    text = RECORDED.replace(old, new, 1)
    line = text[:text.index(at)].count("\n") + 1
    with pytest.raises(RecordingError) as caught:
        parse_site(text, "rec/site.toml")
    assert (caught.value.file, caught.value.line) == (Path("rec/site.toml"), line)
    assert str(caught.value).startswith(f"rec/site.toml:{line}: ") and fragment in str(caught.value)


def test_a_site_needs_mobile_nodes_and_formations(tmp_path):
    text = GOOD[:GOOD.index("[[mobile_nodes]]")] + GOOD[GOOD.index("[[gateways]]"):]
    text = text.replace('site = "lab"', 'site = "lab"\nmobile_nodes = []\nformations = []')
    with pytest.raises(ConfigError, match=r"length >= 1 - at `\$\.mobile_nodes`"):
        load_site(write(tmp_path, text))


def test_services_that_need_radio_addresses_name_the_node_without_one(tmp_path):
    path = write(tmp_path, GOOD.replace('name = "mn2"\naddress = 0x0202', 'name = "mn2"'))
    site = load_site(path)
    assert site.mn_by_address.keys() == {0x0201}
    require_addresses(site, path, ["rn1", "rn2", "mn1"], "cofuse test")
    with pytest.raises(ConfigError, match=rf"^{path}: `\$\.mobile_nodes\[1\]\.address` is "
                                          r"missing: cofuse test needs the radio address of 'mn2'"):
        require_addresses(site, path, site.node_names, "cofuse test")


AWKWARD = [0.1, 1 / 3, 2 / 3 * 1e-300, 5e-324, 1.7976931348623157e308, -0.0, 2.0 ** 53 + 2,
           1e16, 1e-7, 123456.789e10, math.pi, -math.e * 1e5, 0.30000000000000004]


def bits(values):
    return [struct.pack("<d", v) for v in values]


def test_written_toml_gives_back_the_same_float64_bits(tmp_path):
    rng = np.random.default_rng(11)
    noise = (rng.standard_normal(40) * 10.0 ** rng.integers(-12, 12, 40)).tolist()
    values = AWKWARD + noise
    rns = [ReferenceNode(name=f"rn{k}", position=[values[k], values[-1 - k]],
                         height=values[(k + 3) % len(values)], address=0x0100 + k)
           for k in range(len(values))]
    tag = MobileNode(name="tag", height=1.0 / 7.0, espresense_id="iBeacon:e5b9-0-0")
    site = Site(site="awkward", dim=2, reference_nodes=rns, mobile_nodes=[tag],
                formations=[Formation(name="robot", nodes=["tag"], body_offsets=[[0.0, -0.0]])],
                outline=[[values[k], values[k + 1]] for k in range(0, 12, 2)],
                source='quotes " and \\ and \u00e9', licence="CC0")
    write_site(site, tmp_path / "site.toml", comment="two\nlines")
    text = (tmp_path / "site.toml").read_text()
    assert text.startswith("# two\n# lines\n")
    for loaded in (load_site(tmp_path / "site.toml"), parse_site(text)):
        assert loaded == site
        assert bits(loaded.rn_positions.ravel()) == bits(site.rn_positions.ravel())
        assert bits(loaded.rn_heights) == bits(site.rn_heights)
        assert bits(loaded.outline_vertices.ravel()) == bits(np.ravel(site.outline))
        assert bits(loaded.formations[0].body_offsets[0]) == bits([0.0, -0.0])


def test_an_error_in_a_written_file_points_at_its_line(tmp_path):
    """msgspec's encoder writes short tables inline (`mobile_nodes = [ { ... }, ]`): the line of
    an entry is still found."""
    site = load_site(write(tmp_path, GOOD))
    text = format_site(site)
    lines = text.splitlines()
    at = next(n for n, line in enumerate(lines, start=1) if '"mn2"' in line)
    assert lines[at - 1].lstrip().startswith("{")
    broken = text.replace("address = 514", 'address = "514"')
    with pytest.raises(RecordingError) as caught:
        parse_site(broken, "w/site.toml")
    assert caught.value.line == at and "$.mobile_nodes[1].address" in str(caught.value)


def test_the_written_file_omits_what_is_not_set(tmp_path):
    text = format_site(load_site(write(tmp_path, GOOD)))
    for absent in ("height", "outline", "source", "espresense_id", "format_version", "units"):
        assert absent not in text
    assert msgspec.toml.decode(text)["reference_nodes"][1] == {
        "name": "rn2", "position": [5.0, 0.0], "address": 0x0102}


def test_node_in_two_formations(tmp_path):
    text = GOOD + '[[formations]]\nname = "cart2"\nnodes = ["mn2"]\nbody_offsets = [[0.0, 0.0]]\n'
    with pytest.raises(ConfigError, match=r"formations\[1\].nodes\[0\].*already in formation 'cart'"):
        load_site(write(tmp_path, text))


def test_mobile_node_without_formation(tmp_path):
    text = GOOD + '[[mobile_nodes]]\nname = "mn3"\naddress = 0x0203\n'
    with pytest.raises(ConfigError, match=r"mobile_nodes\[2\].*no formation"):
        load_site(write(tmp_path, text))


def test_toml_syntax_error_names_file(tmp_path):
    path = write(tmp_path, GOOD + "oops = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_site(path)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_site(tmp_path / "absent.toml")


def test_every_site_in_the_format_document_loads():
    doc = (Path(__file__).resolve().parents[2] / "docs" / "recording-format.md").read_text()
    blocks = doc.split("```toml\n")[1:]
    assert len(blocks) == 3
    sites = [parse_site(block[:block.index("```")]) for block in blocks]
    full = sites[1]
    assert full.has_heights and full.gateways[0].port == "/dev/ttyACM0"
    assert full.mobile_nodes[0].espresense_id.startswith("iBeacon:")
