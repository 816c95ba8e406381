"""Site configuration: the shipped files load; each kind of mistake names the file and the key."""

from pathlib import Path

import pytest

from cofuse.shared.config import ConfigError, load_site_config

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


def write(tmp_path, text):
    path = tmp_path / "site.toml"
    path.write_text(text)
    return path


def test_shipped_site_files_load():
    site = load_site_config(CONFIGS / "site.toml")
    assert site.dim == 2 and len(site.reference_nodes) == 10 and len(site.formations) >= 2
    assert [f.body_offsets[1] for f in site.formations] == [[0.0, -0.5]] * len(site.formations)
    site3 = load_site_config(CONFIGS / "site-3d.toml")
    assert site3.dim == 3 and len(site3.reference_nodes) == 8
    assert {tuple(rn.position) for rn in site3.reference_nodes} == {
        (x, y, z) for x in (0.0, 8.0) for y in (0.0, 8.0) for z in (0.0, 8.0)}


def test_lookups(tmp_path):
    site = load_site_config(write(tmp_path, GOOD))
    assert site.rn_by_address[0x0102].name == "rn2"
    assert site.mn_by_address[0x0202].name == "mn2"
    assert site.formation_of_node["mn2"].host == "mn1"
    assert site.gateway("gw0").port == "loop://"
    with pytest.raises(KeyError, match="gw9"):
        site.gateway("gw9")


@pytest.mark.parametrize("old, new, fragments", [
    ('port = "loop://"', 'port = "loop://"\nbaud = 9600', ["unknown field `baud`", "$.gateways[0]"]),
    ('address = 0x0102', 'address = "0x0102"', ["Expected `int`", "$.reference_nodes[1].address"]),
    ('position = [5.0, 0.0]\n', '\n', ["missing required field `position`", "$.reference_nodes[1]"]),
    ('address = 0x0202', 'address = 0x0101', ["$.mobile_nodes[1].address", "0x0101",
                                              "$.reference_nodes[0].address"]),
    ('position = [5.0, 0.0]', 'position = [5.0, 0.0, 1.0]', ["$.reference_nodes[1].position",
                                                             "3 coordinates"]),
    ('address = 0x0201', 'address = 0x10000', ["$.mobile_nodes[0].address"]),
    ('nodes = ["mn1", "mn2"]', 'nodes = ["mn1", "mn3"]', ["$.formations[0].nodes[1]", "mn3"]),
    ('[[0.0, 0.0], [0.0, -0.5]]', '[[0.1, 0.0], [0.0, -0.5]]', ["$.formations[0].body_offsets[0]"]),
    ('[[0.0, 0.0], [0.0, -0.5]]', '[[0.0, 0.0]]', ["$.formations[0].body_offsets", "1 offsets"]),
    ('name = "rn2"', 'name = "rn1"', ["$.reference_nodes[1].name", "already used"]),
    ('name = "rn2"', 'name = "rn/2"', ["$.reference_nodes[1].name"]),
    ('dim = 2', 'dim = 4', ["$.dim"]),
    ('nodes = ["mn1", "mn2"]', 'nodes = ["mn1"]', ["$.formations[0].body_offsets"]),
])
def test_mistakes_name_file_and_key(tmp_path, old, new, fragments):
    assert old in GOOD
    path = write(tmp_path, GOOD.replace(old, new, 1))
    with pytest.raises(ConfigError) as info:
        load_site_config(path)
    message = str(info.value)
    assert message.startswith(str(path))
    for fragment in fragments:
        assert fragment in message


def test_node_in_two_formations(tmp_path):
    text = GOOD + '[[formations]]\nname = "cart2"\nnodes = ["mn2"]\nbody_offsets = [[0.0, 0.0]]\n'
    with pytest.raises(ConfigError, match=r"formations\[1\].nodes\[0\].*already in formation 'cart'"):
        load_site_config(write(tmp_path, text))


def test_mobile_node_without_formation(tmp_path):
    text = GOOD + '[[mobile_nodes]]\nname = "mn3"\naddress = 0x0203\n'
    with pytest.raises(ConfigError, match=r"mobile_nodes\[2\].*no formation"):
        load_site_config(write(tmp_path, text))


def test_toml_syntax_error_names_file(tmp_path):
    path = write(tmp_path, GOOD + "oops = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_site_config(path)


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        load_site_config(tmp_path / "absent.toml")


def test_espresense_ids_default_to_none_and_are_read(tmp_path):
    site = load_site_config(write(tmp_path, GOOD))
    assert [rn.espresense_id for rn in site.reference_nodes] == [None, None]
    text = GOOD.replace('name = "mn1"\n', 'name = "mn1"\nespresense_id = "irk:0123abcd"\n', 1)
    assert load_site_config(write(tmp_path, text)).mobile_nodes[0].espresense_id == "irk:0123abcd"


@pytest.mark.parametrize("edits, fragments", [
    # An explicit id that is another node's name (its default id) would map two nodes to one.
    ([('name = "rn2"\n', 'name = "rn2"\nespresense_id = "rn1"\n')],
     ["$.reference_nodes[1].espresense_id", "'rn1'", "$.reference_nodes[0].name"]),
    ([('name = "mn1"\n', 'name = "mn1"\nespresense_id = "phone"\n'),
      ('name = "mn2"\n', 'name = "mn2"\nespresense_id = "phone"\n')],
     ["$.mobile_nodes[1].espresense_id", "$.mobile_nodes[0].espresense_id"]),
    # One topic level: no separator, wildcard or whitespace, not empty.
    ([('name = "rn2"\n', 'name = "rn2"\nespresense_id = "living/room"\n')],
     ["$.reference_nodes[1].espresense_id"]),
    ([('name = "mn1"\n', 'name = "mn1"\nespresense_id = "irk:+"\n')],
     ["$.mobile_nodes[0].espresense_id"]),
    ([('name = "rn1"\n', 'name = "rn1"\nespresense_id = ""\n')],
     ["$.reference_nodes[0].espresense_id"]),
])
def test_espresense_id_mistakes(tmp_path, edits, fragments):
    text = GOOD
    for old, new in edits:
        assert old in text
        text = text.replace(old, new, 1)
    with pytest.raises(ConfigError) as info:
        load_site_config(write(tmp_path, text))
    for fragment in fragments:
        assert fragment in str(info.value)


def test_espresense_ids_of_nodes_and_devices_are_separate(tmp_path):
    """A reference node and a mobile node may share an id: one is a topic's node level, the
    other its device level."""
    text = GOOD.replace('name = "mn1"\n', 'name = "mn1"\nespresense_id = "rn1"\n', 1)
    assert load_site_config(write(tmp_path, text)).mobile_nodes[0].espresense_id == "rn1"
