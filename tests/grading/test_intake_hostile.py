"""Intake under attack: no entry of a submissions folder may raise, block or share a file key."""

from __future__ import annotations

import copy
import hashlib
import json
import os
import re
import threading
import time
import unicodedata
from pathlib import Path

import nbformat
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from grader import authoring, batch, finding, intake
from grading_support import LEVEL, SOURCE, filled

CONTROL = re.compile("[\x00-\x1f\x7f-\x9f\u202a-\u202e\u2066-\u2069]")


@pytest.fixture(scope="module")
def session():
    return authoring.load_session(SOURCE)


def within(seconds: float, fn, *args, **kwargs):
    """``fn(*args, **kwargs)``, failing the test (instead of hanging it) if it blocks."""
    box = {}

    def target():
        try:
            box["value"] = fn(*args, **kwargs)
        except BaseException as exc:  # reported below
            box["error"] = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"{getattr(fn, '__name__', fn)} blocked for {seconds} s"
    if "error" in box:
        raise box["error"]
    return box["value"]


def write_nb(path: Path, nb) -> Path:
    path.write_text(nb if isinstance(nb, str) else json.dumps(nb), encoding="utf-8")
    return path


def read_nb(tmp_path, session, nb, name="x.ipynb", **kw) -> intake.Intake:
    path = tmp_path / name
    if isinstance(nb, bytes):
        path.write_bytes(nb)
    else:
        write_nb(path, nb)
    return within(10, intake.read_submission, path, session, **kw)


def assert_valid(got: intake.Intake) -> None:
    assert got.error == "" and got.nb is not None, got.error
    nbformat.validate(got.nb)
    json.dumps(got.nb, allow_nan=False).encode("utf-8")  # plain, encodable JSON
    nbformat.writes(got.nb)


def deep(levels: int, leaf=1):
    value = leaf
    for _ in range(levels):
        value = [value]
    return value


def deep_text(levels: int) -> str:
    return "[" * levels + "1" + "]" * levels


# --------------------------------------------------------------------------- invalid metadata

def _set(path, value):
    def mutate(nb):
        target = nb
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
    return mutate


CODE = 3  # the q1 code cell of the fixture
METADATA_ATTACKS = {
    "tags-string": _set(["cells", CODE, "metadata", "tags"], "exam"),
    "tags-number": _set(["cells", CODE, "metadata", "tags"], 3),
    "tags-duplicates-commas": _set(["cells", CODE, "metadata", "tags"], ["a", "a", "b,c", 7, ""]),
    "collapsed-string": _set(["cells", CODE, "metadata", "collapsed"], "yes"),
    "scrolled-number": _set(["cells", CODE, "metadata", "scrolled"], 5),
    "jupyter-not-object": _set(["cells", CODE, "metadata", "jupyter"], [1]),
    "execution-bad-date": _set(["cells", CODE, "metadata", "execution"], {"iopub.status.busy": 3}),
    "markdown-name-number": _set(["cells", 0, "metadata", "name"], 12),
    "raw-format-number": _set(["cells", 0, "cell_type"], "raw") ,
    "cell-metadata-list": _set(["cells", CODE, "metadata"], ["not", "an", "object"]),
    "kernelspec-incomplete": _set(["metadata", "kernelspec"], {"name": 3}),
    "language-info-bad": _set(["metadata", "language_info"], {"name": ["python"]}),
    "orig-nbformat-bad": _set(["metadata", "orig_nbformat"], "four"),
    "title-list": _set(["metadata", "title"], [1, 2]),
    "authors-string": _set(["metadata", "authors"], "me"),
    "notebook-metadata-list": _set(["metadata"], [1]),
    "reserved-grader-key": _set(["cells", CODE, "metadata", "grader_extraction"], True),
    "bad-cell-id": _set(["cells", CODE, "id"], "no spaces allowed!"),
    "long-cell-id": _set(["cells", CODE, "id"], "x" * 65),
    "duplicate-cell-id": _set(["cells", CODE, "id"], "title"),
    "numeric-cell-id": _set(["cells", CODE, "id"], 12),
    "unknown-cell-type": _set(["cells", 0, "cell_type"], "heading"),
    "junk-outputs": _set(["cells", CODE, "outputs"], [{"output_type": "nonsense", "x": deep(50)}]),
    "junk-attachments": _set(["cells", 0, "attachments"], {"a.png": 3}),
    "junk-execution-count": _set(["cells", CODE, "execution_count"], "many"),
    "extra-cell-field": _set(["cells", CODE, "surprise"], {"x": 1}),
    "deep-cell-metadata": _set(["cells", CODE, "metadata", "deep"], deep(600)),
    "deep-notebook-metadata": _set(["metadata", "deep"], deep(600)),
    "wide-metadata": _set(["cells", CODE, "metadata", "wide"], list(range(150_000))),
    "huge-float-metadata": _set(["cells", CODE, "metadata", "big"], [1e308, "<1e400>", "<-1e400>"]),
}


@pytest.mark.parametrize("attack", sorted(METADATA_ATTACKS))
def test_invalid_metadata_is_dropped_or_repaired_and_the_notebook_validates(tmp_path, session, attack):
    nb = filled()
    if attack == "raw-format-number":
        nb["cells"][0]["metadata"]["format"] = 3
    METADATA_ATTACKS[attack](nb)
    text = json.dumps(nb).replace('"<1e400>"', "1e400").replace('"<-1e400>"', "-1e400")
    got = read_nb(tmp_path, session, text)
    assert_valid(got)
    assert [c.source for c in got.nb.cells] == ["".join(c["source"]) if isinstance(c["source"], list)
                                                else c["source"] for c in filled()["cells"]]
    if attack != "notebook-metadata-list":
        assert got.nb.metadata["course"]["session"] == session.session_id
    assert "grader_extraction" not in json.dumps(got.nb)
    assert len({c.id for c in got.nb.cells}) == len(got.nb.cells)
    assert all(c.get("outputs", []) == [] for c in got.nb.cells)


def test_the_repairs_are_told_in_the_note(tmp_path, session):
    nb = filled()
    nb["cells"][CODE]["metadata"]["tags"] = "exam"
    got = read_nb(tmp_path, session, nb)
    assert_valid(got)
    assert got.nb.cells[CODE].metadata.tags == ["exam"]
    assert "tags" in got.note and f"cell {CODE + 1}" in got.note
    nb = filled()
    nb["metadata"]["kernelspec"] = {"name": "\x1b[31mpython"}
    nb["cells"][CODE]["metadata"]["\x1b]0;pwned\x07"] = {"x": deep(100)}
    got = read_nb(tmp_path, session, nb)
    assert_valid(got)
    assert "kernelspec" in got.note and "nested over" in got.note
    assert "\x1b" not in got.note and not CONTROL.search(got.note)
    assert "kernelspec" not in got.nb.metadata
    assert read_nb(tmp_path, session, filled()).note == ""  # nothing to tell for a clean notebook


def test_tens_of_thousands_of_tags_are_repaired_in_linear_time(tmp_path, session):
    # one tag duplicated at the end: the repair must deduplicate 90,000 tags (quadratic
    # deduplication took minutes here, blocking the whole batch)
    tags = [f"t{i}" for i in range(90_000)]
    nb = filled()
    nb["cells"][CODE]["metadata"]["tags"] = tags + ["t0", "t1,t2"]
    path = write_nb(tmp_path / "x.ipynb", nb)
    got = within(60, intake.read_submission, path, session)
    assert_valid(got)
    assert got.nb.cells[CODE].metadata.tags == tags and "'tags'" in got.note


def test_lone_surrogates_and_odd_strings_become_encodable(tmp_path, session):
    text = json.dumps(filled()).replace("import numpy as np", "import numpy as np  # \\ud800 \\udfff")
    got = read_nb(tmp_path, session, text)
    assert_valid(got)
    assert "import numpy as np  # \ufffd \ufffd" in got.nb.cells[1].source  # one per surrogate


@pytest.mark.parametrize("text, words", [
    (deep_text(100_000), "nested too deeply"),
    ('{"nbformat": 4, "metadata": {}, "cells": ' + deep_text(900) + "}", "cell 1 is not a notebook cell"),
    ('{"nbformat": 4, "metadata": {}, "cells": [{"cell_type": "code", "source": ' + deep_text(900) + "}]}",
     "cell 1 has no text source"),
    ('{"nbformat": 4, "metadata": {}, "cells": [], "x": NaN}', "NaN is not a JSON value"),
    ('{"nbformat": 4, "metadata": {"a": -Infinity}, "cells": []}', "Infinity is not a JSON value"),
    ('{"nbformat": 4, "metadata": {}, "cells": [], "n": ' + "9" * 5000 + "}", "not valid JSON"),
    ('{"nbformat": 3, "metadata": {}, "worksheets": [{"cells": ' + deep_text(900) + "}]}", "upgrade"),
    ('{"nbformat": 1e400, "cells": []}', "no nbformat version"),
    ('{"nbformat": true, "cells": []}', "no nbformat version"),
    ('{"nbformat": 4, "metadata": {}, "cells": [{"cell_type": ["code"], "source": ""}]}',
     "cell 1 is not a notebook cell"),
], ids=["deep-array", "deep-cells", "deep-source", "nan", "infinity", "huge-int", "deep-v3", "huge-float",
        "bool-version", "list-cell-type"])
def test_hostile_json_is_an_error_never_an_exception(tmp_path, session, text, words):
    got = read_nb(tmp_path, session, text)
    assert got.nb is None and words in got.error, got.error
    assert len(got.digest) == 64


def test_deep_v3_metadata_is_trimmed_before_the_upgrade(tmp_path, session):
    v3 = nbformat.writes(nbformat.convert(copy.deepcopy(session.notebook), 3), version=3)
    data = json.loads(v3)
    data["metadata"]["deep"] = deep(700)
    data["worksheets"][0]["cells"][0]["metadata"] = {"deep": deep(700), "tags": "exam"}
    got = read_nb(tmp_path, session, json.dumps(data))
    assert_valid(got)
    assert "def softplus" in "\n".join(c.source for c in got.nb.cells)


def test_a_long_v3_notebook_keeps_every_line_and_a_non_text_input_is_refused(tmp_path, session):
    # only metadata counts against MAX_METADATA_ITEMS: more source lines than that are kept
    v3 = json.loads(nbformat.writes(nbformat.convert(copy.deepcopy(session.notebook), 3), version=3))
    cells = v3["worksheets"][0]["cells"]
    index, code = next((i, c) for i, c in enumerate(cells) if c["cell_type"] == "code")
    lines = [f"x{i} = {i}\n" for i in range(intake.MAX_METADATA_ITEMS + 1)]
    code["input"] = lines
    got = read_nb(tmp_path, session, json.dumps(v3))
    assert_valid(got)
    assert got.nb.cells[index].source == "".join(lines) and got.note == ""
    assert "def softplus" in "\n".join(c.source for c in got.nb.cells)
    code["input"] = [1, 2]
    got = read_nb(tmp_path, session, json.dumps(v3))
    assert got.nb is None and got.error == f"cell {index + 1} has no text source"


def test_recursion_anywhere_in_the_rebuild_is_caught(tmp_path, session, monkeypatch):
    def boom(*args, **kwargs):
        raise RecursionError("maximum recursion depth exceeded")

    monkeypatch.setattr(intake.nbformat, "from_dict", boom)
    got = read_nb(tmp_path, session, filled())
    assert got.nb is None and "nested too deeply" in got.error and len(got.digest) == 64
    monkeypatch.setattr(intake.nbformat, "from_dict", lambda *a: 1 / 0)
    got = read_nb(tmp_path, session, filled())
    assert got.nb is None and "ZeroDivisionError" in got.error


# --------------------------------------------------------------------------- file types

def test_a_named_pipe_is_refused_without_blocking(tmp_path, session):
    fifo = tmp_path / "x.ipynb"
    os.mkfifo(fifo)
    got = within(5, intake.read_submission, fifo, session)
    assert got.nb is None and "named pipe" in got.error
    assert within(5, intake.file_digest, fifo) == ("", got.error)


def test_devices_folders_links_and_nonsense_paths(tmp_path, session):
    assert "a device" in within(5, intake.read_submission, "/dev/zero", session).error
    assert "a folder" in within(5, intake.read_submission, tmp_path, session).error
    link = tmp_path / "l.ipynb"
    link.symlink_to(SOURCE)
    assert "symbolic link" in intake.read_submission(link, session).error
    assert intake.file_digest(link)[0] == ""
    for nonsense in (None, 3, tmp_path / "nul\x00.ipynb", tmp_path / ("x" * 300 + ".ipynb")):
        got = intake.read_submission(nonsense, session)
        assert got.nb is None and got.error
        digest, error = intake.file_digest(nonsense)
        assert digest == "" and error


def test_a_file_swapped_after_the_type_check_is_still_refused(tmp_path, session, monkeypatch):
    # lstat says "regular file", then the open must still refuse a link or a pipe
    real_lstat = os.lstat
    regular = real_lstat(SOURCE)
    monkeypatch.setattr(intake.os, "lstat",
                        lambda path, *a, **k: regular if "swap" in str(path) else real_lstat(path, *a, **k))
    link = tmp_path / "swap-link.ipynb"
    link.symlink_to(SOURCE)
    assert "symbolic link" in intake.read_submission(link, session).error
    fifo = tmp_path / "swap-fifo.ipynb"
    os.mkfifo(fifo)
    assert "named pipe" in within(5, intake.read_submission, fifo, session).error


def test_file_digest_matches_the_intake_and_respects_the_cap(tmp_path, session):
    path = write_nb(tmp_path / "x.ipynb", filled())
    digest, error = intake.file_digest(path)
    assert error == "" and digest == hashlib.sha256(path.read_bytes()).hexdigest()
    assert digest == intake.read_submission(path, session).digest
    digest, error = intake.file_digest(path, max_bytes=100)
    assert digest == "" and "limit" in error
    assert intake.read_submission(path, session, max_bytes=100).error == error
    assert "cannot be read" in intake.file_digest(tmp_path / "absent.ipynb")[1]


# --------------------------------------------------------------------------- cost

def empty_cells(n: int) -> str:
    cell = {"cell_type": "code", "execution_count": None, "metadata": {}, "outputs": [], "source": ""}
    nb = filled()
    nb["cells"] = nb["cells"] + [cell] * n
    return json.dumps(nb)


def test_too_many_cells_are_refused_before_building_anything(tmp_path, session, monkeypatch):
    text = empty_cells(100_000)
    built = []
    real = intake.nbformat.from_dict
    monkeypatch.setattr(intake.nbformat, "from_dict", lambda d: built.append(1) or real(d))
    start = time.perf_counter()
    got = read_nb(tmp_path, session, text)
    seconds = time.perf_counter() - start
    assert got.nb is None and f"over the limit of {intake.MAX_CELLS}" in got.error
    assert built == [] and seconds < 3, seconds
    cells = len(filled()["cells"])
    assert_valid(read_nb(tmp_path, session, empty_cells(intake.MAX_CELLS - cells)))
    assert "over the limit" in read_nb(tmp_path, session, empty_cells(intake.MAX_CELLS - cells + 1)).error


def test_a_20_mb_notebook_is_read_in_well_under_a_second(tmp_path, session):
    nb = filled()
    image = {"output_type": "display_data", "metadata": {},
             "data": {"image/png": "iVBORw0KGgo" * 6_000, "text/plain": ["<Figure>"]}}
    code = [cell for cell in nb["cells"] if cell["cell_type"] == "code"]
    for cell in code:
        cell["outputs"] = [image] * (19 * 2**20 // (len(json.dumps(image)) * len(code)))
    text = json.dumps(nb)
    assert 15 * 2**20 < len(text) < intake.MAX_BYTES
    path = write_nb(tmp_path / "big.ipynb", text)
    best = min(_timed(intake.read_submission, path, session) for _ in range(3))
    got = intake.read_submission(path, session)
    assert_valid(got)
    print(f"\nreading a {len(text) / 2**20:.1f} MB notebook took {best:.3f} s")
    assert best < 1.0, best  # about 0.2 s on an idle core


def _timed(fn, *args) -> float:
    start = time.perf_counter()
    fn(*args)
    return time.perf_counter() - start


# --------------------------------------------------------------------------- keys

def decode_key(key: str) -> str:
    """The inverse of the escape form of file_key."""
    raw = bytearray()
    i = 0
    while i < len(key):
        if key[i] == "~":
            raw.append(int(key[i + 1:i + 3], 16))
            i += 3
        else:
            raw.append(ord(key[i]))
            i += 1
    return raw.decode("utf-8", "surrogatepass")


KEY_FORM = re.compile(r"[A-Za-z0-9._@+~-]{1,100}")


def assert_good_key(student: str) -> str:
    key = intake.file_key(student)
    assert KEY_FORM.fullmatch(key) and not key.startswith("."), key
    assert len(key.encode("ascii")) <= intake.MAX_KEY_BYTES
    if "~~" in key:
        raw = student.encode("utf-8", "surrogatepass")
        assert key.endswith("~~" + hashlib.sha256(raw).hexdigest())
    else:
        assert decode_key(key) == student
    return key


@settings(max_examples=500, deadline=None)
@given(st.text(alphabet=st.characters(min_codepoint=0, max_codepoint=0x10FFFF), max_size=120))
def test_every_key_is_a_safe_bounded_name_that_gives_its_id_back(student):
    assert_good_key(student)


@settings(max_examples=200, deadline=None)
@given(st.text(max_size=40), st.text(max_size=40))
def test_distinct_ids_have_distinct_keys(a, b):
    if a != b:
        assert intake.file_key(a) != intake.file_key(b)


def test_keys_resist_collision_attempts(tmp_path):
    long_a, long_b = "a" * 240, "a" * 239 + "b"
    tricky = ["José", unicodedata.normalize("NFD", "José"), "Jos~C3~A9", "Jos_-x", "Ann", "ann", "ANN",
              "a b", "a_b", "a~20b", "a%20b", "", ".", "..", "...", "/", "\x00", "~", "~~", "~7E",
              long_a, long_b, long_a + "c", intake.file_key(long_a), intake.file_key(long_b),
              intake.file_key("José"), intake.file_key(intake.file_key("José")),
              "é" * 40, "é" * 41, "\ud800", "\udcff", "<script>eve", "-rf", "+", "@"]
    tricky = list(dict.fromkeys(tricky))  # file_key("José") is in it twice
    keys = [assert_good_key(s) for s in tricky]
    assert len(set(keys)) == len(tricky)
    assert intake.file_key("alice.smith") == "alice.smith"
    assert intake.file_key("José") == "Jos~C3~A9"
    for key in keys:  # each is a name the file system takes, with the report suffixes
        (tmp_path / f"{key}.json").write_text("{}")
        (tmp_path / f"{key}.html").write_text("")
    assert len(list(tmp_path.iterdir())) == 2 * len(keys)


# --------------------------------------------------------------------------- finding

def raw_name(folder: Path, name: bytes, content: bytes = b"{}") -> None:
    fd = os.open(os.fsencode(folder) + b"/" + name, os.O_WRONLY | os.O_CREAT, 0o644)
    os.write(fd, content)
    os.close(fd)


def test_non_utf8_names_are_decoded_for_display(tmp_path, session):
    raw_name(tmp_path, b"Jos\xe9.ipynb")             # Latin-1, as zip exports produce
    raw_name(tmp_path, b"\x93Zo\xeb\x94.ipynb")      # cp1252 quotes
    raw_name(tmp_path, b"odd\x81byte.ipynb")         # undefined in cp1252: Latin-1 control, cleaned
    raw_name(tmp_path, "Ünal.ipynb".encode())        # UTF-8
    found = within(10, intake.find_submissions, tmp_path)
    by = {s.student: s for s in found}
    assert sorted(by) == sorted(["José", "“Zoë”", "odd?byte", "Ünal"])
    for entry in found:
        entry.student.encode("utf-8")
        assert entry.path.exists() and not entry.problem
        got = intake.read_submission(entry.path, session)
        assert "no nbformat version" in got.error  # the file was read through its odd name


@pytest.mark.parametrize("names", [
    ["José.ipynb", unicodedata.normalize("NFD", "José.ipynb")],
    [b"Jos\xe9.ipynb", "José.ipynb"],
    ["a\x1b.ipynb", "a\x07.ipynb"],
    ["ann.ipynb", "ann/"],
    ["Zoë.ipynb", unicodedata.normalize("NFD", "Zoë.ipynb"), "Zoë/"],
], ids=["nfc-nfd", "latin1-utf8", "controls", "file-folder", "three"])
def test_one_id_from_several_entries_is_a_problem_not_a_merge(tmp_path, names):
    for name in names:
        if isinstance(name, bytes):
            raw_name(tmp_path, name)
        elif name.endswith("/"):
            (tmp_path / name).mkdir()
            (tmp_path / name / "hw.ipynb").write_text("{}")
        else:
            (tmp_path / name).write_text("{}")
    (tmp_path / "other.ipynb").write_text("{}")
    found = intake.find_submissions(tmp_path)
    assert len(found) == 2 and found[-1].student == "other" and not found[-1].problem
    shared = found[0]
    assert shared.path is None and "several entries for one student" in shared.problem
    assert len({s.student for s in found}) == len({s.key for s in found}) == 2


def test_case_variations_are_distinct_students(tmp_path):
    for name in ("Ann", "ann", "ANN"):
        (tmp_path / f"{name}.ipynb").write_text("{}")
    found = intake.find_submissions(tmp_path)
    assert [s.student for s in found] == ["ANN", "Ann", "ann"]
    assert not any(s.problem for s in found) and len({s.key for s in found}) == 3


def test_control_characters_in_names_never_reach_the_student_id(tmp_path):
    for name in ("eve\x1b[31m.ipynb", "bob\u202egpj.ipynb", "tab\tname.ipynb", "new\nline"):
        if name.endswith(".ipynb"):
            (tmp_path / name).write_text("{}")
        else:
            (tmp_path / name).mkdir()
            (tmp_path / name / "a.ipynb").write_text("{}")
    found = intake.find_submissions(tmp_path)
    assert sorted(s.student for s in found) == ["bob?gpj", "eve?[31m", "new line", "tab name"]
    assert all(s.path is not None for s in found)


def test_pipes_devices_and_links_in_the_folder_never_block(tmp_path, session):
    os.mkfifo(tmp_path / "pipe.ipynb")
    os.mkfifo(tmp_path / "pipe-not-a-notebook")
    (tmp_path / "inner").mkdir()
    os.mkfifo(tmp_path / "inner" / "hw.ipynb")
    (tmp_path / "dev.ipynb").symlink_to("/dev/zero")
    (tmp_path / "loop.ipynb").symlink_to(tmp_path / "loop.ipynb")
    (tmp_path / "linked").symlink_to(tmp_path / "inner")
    found = {s.student: s for s in within(10, intake.find_submissions, tmp_path)}
    assert sorted(found) == ["dev", "inner", "linked", "loop", "pipe"]
    assert "symbolic link" in found["linked"].problem
    for student, words in (("pipe", "named pipe"), ("inner", "named pipe"), ("dev", "symbolic link"),
                           ("loop", "symbolic link")):
        got = within(5, intake.read_submission, found[student].path, session)
        assert words in got.error, (student, got.error)


def test_a_folder_nested_thousands_deep_is_searched_only_so_far(tmp_path):
    here = os.getcwd()
    levels = 1_500  # 4,500 bytes of path: beyond PATH_MAX
    try:
        os.chdir(tmp_path)
        os.mkdir("deep")
        os.chdir("deep")
        for _ in range(levels):
            os.mkdir("dd")
            os.chdir("dd")
        Path("buried.ipynb").write_text("{}")
        os.chdir(tmp_path)
        near = tmp_path / "near"
        (near / "a" / "b" / "c").mkdir(parents=True)
        (near / "a" / "b" / "c" / "hw.ipynb").write_text("{}")
        found = {s.student: s for s in within(10, intake.find_submissions, tmp_path)}
        assert "searched at most" in found["deep"].problem and found["deep"].path is None
        assert found["near"].path == near / "a" / "b" / "c" / "hw.ipynb"
    finally:
        os.chdir(tmp_path / "deep")
        for _ in range(levels):
            os.chdir("dd")
        os.unlink("buried.ipynb")
        for _ in range(levels):
            os.chdir("..")
            os.rmdir("dd")
        os.chdir(here)


def test_a_huge_student_folder_is_scanned_only_so_far(tmp_path, monkeypatch):
    monkeypatch.setattr(finding, "MAX_FOLDER_ENTRIES", 50)
    crowd = tmp_path / "crowd"
    crowd.mkdir()
    for i in range(200):
        (crowd / f"f{i:03d}.txt").write_text("")
    (found,) = intake.find_submissions(tmp_path)
    assert found.path is None and "searched at most" in found.problem


def test_an_entry_that_cannot_be_looked_at_is_a_problem(tmp_path, monkeypatch):
    (tmp_path / "ann.ipynb").write_text("{}")
    (tmp_path / "ben.ipynb").write_text("{}")
    real = os.lstat

    def failing(path, *a, **k):
        if str(path).endswith("ben.ipynb"):
            raise PermissionError(13, "Permission denied")
        return real(path, *a, **k)

    monkeypatch.setattr(intake.os, "lstat", failing)
    found = {s.student: s for s in intake.find_submissions(tmp_path)}
    assert not found["ann"].problem and "Permission denied" in found["ben"].problem


def test_unreadable_folders_are_problems_or_skipped(tmp_path, monkeypatch):
    for path in ("locked", "ann/locked", "ann/work"):
        (tmp_path / path).mkdir(parents=True)
    (tmp_path / "ann" / "work" / "hw.ipynb").write_text("{}")
    (tmp_path / "ann" / "locked" / "other.ipynb").write_text("{}")
    real = os.scandir

    def failing(path="."):
        if str(path).endswith("locked"):
            raise PermissionError(13, "Permission denied")
        return real(path)

    monkeypatch.setattr(intake.os, "scandir", failing)
    found = {s.student: s for s in intake.find_submissions(tmp_path)}
    assert "cannot be read (Permission denied)" in found["locked"].problem
    assert found["ann"].path == tmp_path / "ann" / "work" / "hw.ipynb"


def test_intake_offers_the_names_of_finding():
    for name in ("find_submissions", "file_key", "display_name", "Submission", "MAX_KEY_BYTES",
                 "MAX_FOLDER_DEPTH", "MAX_FOLDER_ENTRIES"):
        assert getattr(intake, name) is getattr(finding, name) and name in intake.__all__


def test_only_a_missing_folder_raises(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        intake.find_submissions(tmp_path / "nope")
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match="not a folder"):
        intake.find_submissions(tmp_path / "file")
    assert intake.find_submissions(tmp_path) == []


# --------------------------------------------------------------------------- the batch

def test_a_folder_of_hostile_entries_grades_everyone_else(tmp_path, session):
    folder = tmp_path / "submissions"
    folder.mkdir()
    good = json.dumps(filled())
    write_nb(folder / "good.ipynb", good)
    tagged = filled()
    tagged["cells"][CODE]["metadata"]["tags"] = "exam"
    write_nb(folder / "tagged.ipynb", tagged)
    raw_name(folder, b"Jos\xe9.ipynb", good.encode())
    long_id = "l" * 240
    write_nb(folder / f"{long_id}.ipynb", good)
    os.mkfifo(folder / "pipe.ipynb")
    write_nb(folder / "deep.ipynb", deep_text(100_000))
    buried = filled()
    buried["cells"][0]["metadata"] = {"d": "<deep>"}
    write_nb(folder / "deepmeta.ipynb", json.dumps(buried).replace('"<deep>"', deep_text(800)))
    write_nb(folder / "many.ipynb", empty_cells(intake.MAX_CELLS + 1))
    write_nb(folder / "\x1b]0;pwned\x07\x1b[2J.ipynb", '{"nbformat": 4, "cells": NaN}')
    write_nb(folder / unicodedata.normalize("NFD", "twïn.ipynb"), good)
    write_nb(folder / "twïn.ipynb", good)
    rows = batch.grade_folder(session, folder, tmp_path / "out", jobs=1, cell_timeout=10,
                              sandbox=LEVEL, cache_dir=tmp_path / "cache", progress=False)
    by = {r["student"]: r for r in rows}
    graded = ("good", "tagged", "José", long_id, "deepmeta")
    for student in graded:
        assert (by[student]["status"], by[student]["total"]) == ("ok", session.max_points), by[student]
    assert "tags" in by["tagged"]["message"]
    expected = {"pipe": "named pipe", "deep": "nested too deeply", "many": "over the limit",
                "?]0;pwned??[2J": "not valid JSON", "twïn": "several entries"}
    for student, words in expected.items():
        assert words in by[student]["message"], by[student]
    out = tmp_path / "out"
    results = sorted(p.name for p in (out / "results").iterdir())
    pages = sorted(p.name for p in (out / "feedback").iterdir())
    assert len(results) == len(pages) == len(rows) == len(graded) + len(expected)
    assert all(len(name.encode()) <= intake.MAX_KEY_BYTES + 5 for name in results + pages)
    for text in [(out / "grades.csv").read_text(encoding="utf-8"), (out / "summary.html").read_text()] + \
            [(out / "feedback" / p).read_text(encoding="utf-8") for p in pages]:
        assert "\x1b" not in text and not CONTROL.search(text.replace("\n", ""))
    csv = (out / "grades.csv").read_bytes()
    again = batch.grade_folder(session, folder, tmp_path / "out", jobs=1, cell_timeout=10,
                               sandbox=LEVEL, cache_dir=tmp_path / "cache", progress=False)
    assert [r["student"] for r in again] == [r["student"] for r in rows]
    assert (out / "grades.csv").read_bytes() == csv
