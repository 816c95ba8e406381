"""Property tests of the recording reader, `shared.recording.reader.load_recording` (issue 9):
whatever a recording folder holds — a valid recording edited at random, files replaced by
arbitrary bytes, files missing — loading it gives a Recording or raises RecordingError (which every
command turns into exit 2 with the file, line and column), never another exception and never a
hang; and a recording that loads can be read as the messages of a live pipeline (`rss_batches`,
`inter_formation_links`, what `cofuse track` does next).

1000 examples per property (the `ci` hypothesis profile, tests/unit/conftest.py).
"""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

from cofuse.shared.recording.files import RecordingError
from cofuse.shared.recording.reader import load_recording
from cofuse.shared.recording.to_messages import inter_formation_links, rss_batches
from hypothesis import example, given
from hypothesis import strategies as st

# Inline tables, as msgspec's TOML encoder writes a site (errors are then located through the
# `reference_nodes = [` array rather than `[[reference_nodes]]` headers).
SITE = """site = "t"
dim = 2
outline = [[-1.0, -1.0], [5.0, -1.0], [5.0, 4.0]]
reference_nodes = [
    { name = "rn1", position = [0.0, 0.0] },
    { name = "rn2", position = [4.0, 0.0] },
    { name = "rn3", position = [0.0, 3.0] },
]
mobile_nodes = [{ name = "a" }, { name = "b" }, { name = "c" }]
formations = [
    { name = "pair", nodes = ["a", "b"], body_offsets = [[0.0, 0.0], [0.0, -0.5]] },
    { name = "solo", nodes = ["c"], body_offsets = [[0.0, 0.0]] },
]
"""

FILES = {
    "site.toml": SITE,
    "rss.csv": "t_ns,receiver,transmitter,rss_dbm,beacon_seq\n100,rn1,a,-50.0,7\n"
               "100,rn2,a,-55.5,7\n110,a,b,-40,7\n200,rn1,b,-51.0,\n300,rn3,c,-60.0,8\n"
               "300,c,a,-70.25,8\n",
    "attitude.csv": "t_ns,node,roll,pitch,yaw\n90,a,0.0,0.0,1.5\n95,b,0.0,0.1,-3.0\n",
    "truth.csv": "t_ns,target,x,y\n100,pair,1.0,2.0\n300,c,2.5,0.5\n",
    "model.json": '{"t_ns": 0, "kind": "log", "A": -40.0, "n": 2.0, "sigma": 3.0, '
                  '"n_samples": 0, "residual_sigma": 3.0, "fitted_at_ns": 0, '
                  '"rx_offsets": {"rn1": 1.5}, "mn_link": {"A": -45.0, "n": 2.0, "sigma": 4.0}}',
    "model-updates.jsonl": '{"t_ns": 150, "kind": "log", "A": -41.0, "n": 2.1, "sigma": 3.0, '
                           '"n_samples": 9, "residual_sigma": 3.0, "fitted_at_ns": 140, '
                           '"valid_from_ns": 200, "tx_offsets": {"a": -2.0}}\n',
}

# What an edit puts in: numbers at and beyond every limit (int64, float64, Python's 4300-digit
# int conversion), words that look like numbers, the characters that delimit CSV, TOML and JSON,
# bytes that are not UTF-8, deep nesting, the site's names.
NUMBERS = st.sampled_from([
    "9223372036854775807", "9223372036854775808", "18446744073709551616", "1" * 30, "9" * 5000,
    "-1", "0", "-0", "1e999", "-1e999", "1e-400", "nan", "inf", "-Infinity", "NaN", "0x10",
    "1_000", "\u0663", "\uff11", "+5", ".5", "5.", "-120", "-120.0000001", "0.0", "-0.0",
])
SYNTAX = st.sampled_from([
    ",", "\n", "\r", "\r\n", '"', "'", "\x00", "\ufeff", " ", "", "#", "=", "[", "]", "{", "}",
    ":", "[" * 2000, '{"a":' * 2000, "a = " + "[" * 2000, "\udcff", "\x80", '"schema": 99',
])
TOKENS = NUMBERS | SYNTAX | st.sampled_from(["rn1", "a", "b", "c", "pair", "solo", "t_ns",
                                             "beacon_seq", "dim", "position", "name"]) \
    | st.text(max_size=4)
EDITS = st.lists(st.tuples(st.sampled_from(["cell", "cell", "cell", "insert", "delete", "line",
                                            "cut"]),
                           st.integers(0, 1 << 14), st.integers(0, 1 << 14), TOKENS),
                 min_size=1, max_size=3)
SEPARATORS = re.compile(r"([,=:\[\]{}])")


def edited(text: str, edits) -> str:
    """`text` with `edits` applied: (kind, position, second position, token), positions modulo
    the text's length (or its lines and their pieces)."""
    for kind, position, other, token in edits:
        at = position % (len(text) + 1)
        if kind == "cell":  # one value: a CSV cell, a TOML or JSON value
            lines = text.splitlines(keepends=True) or [""]
            k = position % len(lines)
            body = lines[k].rstrip("\r\n")
            pieces = SEPARATORS.split(body)
            pieces[2 * (other % ((len(pieces) + 1) // 2))] = token
            lines[k] = "".join(pieces) + lines[k][len(body):]
            text = "".join(lines)
        elif kind == "insert":
            text = text[:at] + token + text[at:]
        elif kind == "delete":
            text = text[:at] + text[at + other % 40:]
        elif kind == "line":  # a line repeated, as a bad merge or a restarted writer leaves it
            lines = text.splitlines(keepends=True) or [""]
            k = position % len(lines)
            text = "".join(lines[:k + 1] + lines[k:])
        else:
            text = text[:at]
    return text


# One or two files edited, replaced by arbitrary bytes or by a folder, or missing; the others as
# recorded.
DAMAGE = st.one_of(st.sampled_from(["missing", "folder"]), st.binary(max_size=64), EDITS)
FOLDERS = st.dictionaries(st.sampled_from(sorted(FILES)), DAMAGE, min_size=1, max_size=2).map(
    lambda damaged: dict.fromkeys(FILES, "keep") | damaged)


def write(folder: Path, contents: dict) -> None:
    for name, content in contents.items():
        if content == "missing":
            continue
        if content == "folder":
            (folder / name).mkdir()
            continue
        if isinstance(content, bytes):
            (folder / name).write_bytes(content)
            continue
        text = FILES[name] if content == "keep" else edited(FILES[name], content)
        # "\udcff" stands for the byte 0xFF, which is not UTF-8.
        (folder / name).write_bytes(text.encode("utf-8", "surrogateescape"))


def test_the_unedited_recording_loads():
    with tempfile.TemporaryDirectory() as tmp:
        write(Path(tmp), dict.fromkeys(FILES, "keep"))
        recording = load_recording(tmp)
    assert len(recording.rss) == 6 and recording.model is not None
    assert len(recording.model_updates) == 1 and set(recording.attitude) == {"a", "b"}


def damaged(name: str, *edits) -> dict:
    return dict.fromkeys(FILES, "keep") | {name: list(edits)}


@given(contents=FOLDERS)
# Each of these raised something else before (numpy's OverflowError, int()'s ValueError beyond
# 4300 digits, UnicodeDecodeError, RecursionError from tomllib and msgspec), which every command
# reported as a traceback instead of exit 2 with the place.
@example(contents=damaged("attitude.csv", ("cell", 2, 0, "9223372036854775808")))
@example(contents=damaged("rss.csv", ("cell", 6, 0, "9" * 5000)))
@example(contents=damaged("truth.csv", ("cell", 1, 0, "0" * 5000 + "5")))
@example(contents=damaged("rss.csv", ("cell", 1, 4, "18446744073709551616")))
@example(contents=dict.fromkeys(FILES, "keep") | {"model-updates.jsonl": b"\x80"})
@example(contents=dict.fromkeys(FILES, "keep") | {"site.toml": b"site = \"\xff\""})
@example(contents=damaged("site.toml", ("insert", 0, 0, "a = " + "[" * 2000)))
@example(contents=damaged("site.toml", ("cell", 0, 1, "9" * 5000)))
@example(contents=dict.fromkeys(FILES, "keep")
         | {"model.json": b'{"junk": ' + b"[" * 2000 + b"]" * 2000 + b"}"})
def test_any_folder_loads_or_raises_recording_error(contents):
    with tempfile.TemporaryDirectory() as tmp:
        write(Path(tmp), contents)
        try:
            recording = load_recording(tmp)
        except RecordingError as exc:
            assert exc.file.parent == Path(tmp) or exc.file == Path(tmp)
            return
    for grouping in ("auto", "sequence", "window"):
        rss_batches(recording, grouping=grouping)
    inter_formation_links(recording)
