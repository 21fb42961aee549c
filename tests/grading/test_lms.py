"""LMS intake: Moodle and Canvas downloads (and plain folders) collected into a gradable folder.

Every download here is built by the test with ``zipfile``: realistic names, accents in NFC
and NFD, legacy (unflagged) names, time stamps, and hostile entries.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import stat
import struct
import unicodedata
import zipfile
from pathlib import Path

import pytest

from grader import intake, lms

MOODLE_DIR = "_assignsubmission_file_/"
SMALL = lms.Limits(max_bytes=1024**2, max_archive_bytes=4 * 1024**2, max_depth=3)


def notebook(tag: str) -> bytes:
    """A tiny notebook whose only cell says ``tag`` (to tell which file was kept)."""
    return json.dumps({"nbformat": 4, "nbformat_minor": 5, "metadata": {},
                       "cells": [{"cell_type": "markdown", "id": "c", "metadata": {},
                                  "source": tag}]}).encode()


def entry(name, data, when=(2026, 3, 1, 10, 0, 0), *, mode=None, utc=None):
    """A zip member: (ZipInfo, bytes)."""
    info = zipfile.ZipInfo(name, date_time=when)
    info.compress_type = zipfile.ZIP_DEFLATED
    if mode is not None:
        info.external_attr = mode << 16
    if utc is not None:  # Info-ZIP extended time stamp: modification time, UTC
        info.extra = struct.pack("<HHBi", 0x5455, 5, 1, utc)
    return info, data


def make_zip(entries, path=None) -> bytes:
    """The bytes of a zip of ``entries`` (also written to ``path`` when given)."""
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        for info, data in entries:
            archive.writestr(info, data)
    raw = buffer.getvalue()
    if path is not None:
        Path(path).write_bytes(raw)
    return raw


def legacy(raw: bytes, placeholder: str, real: bytes) -> bytes:
    """``raw`` with an ASCII member name replaced by bytes of the same length (no UTF-8 flag)."""
    assert len(placeholder.encode()) == len(real)
    return raw.replace(placeholder.encode(), real)


def manifest(folder) -> dict:
    return json.loads((Path(folder) / "manifest.json").read_text(encoding="utf-8"))


def by_id(data: dict) -> dict:
    return {s["id"]: s for s in data["students"]}


def cell(path) -> str:
    return json.loads(Path(path).read_bytes())["cells"][0]["source"]


def write_roster(path, text: str, encoding="utf-8-sig") -> Path:
    Path(path).write_bytes(text.encode(encoding))
    return Path(path)


ELODIE_NFD = unicodedata.normalize("NFD", "Élodie Dupré")
ELODIE = "Élodie Dupré"


def moodle_entries(folders: bool):
    """A Moodle download of six participants (folders or flat names)."""
    def name(person, number, area, file):
        prefix = f"{person}_{number}_{area}_"
        return prefix + ("/" + file if folders else file)

    work = make_zip([entry("work/bakery.ipynb", notebook("katherine")),
                     entry("work/data.csv", b"x,y\n")])
    return [
        entry(name("Alan Turing", 10001, "assignsubmission_file", "bakery.ipynb"),
              notebook("alan"), utc=1772359200),  # 2026-03-01T10:00:00Z
        entry(name("Alan Turing", 10001, "assignfeedback_file", "comments.pdf"), b"%PDF"),
        entry(name(ELODIE_NFD, 10002, "assignsubmission_file", "bakery.ipynb"), notebook("elodie")),
        entry(name("Ada Lovelace", 10003, "assignsubmission_onlinetext", "onlinetext.html"),
              b"<p>see file</p>"),
        entry(name("Ada Lovelace", 10003, "assignsubmission_file", "bakery.ipynb"), notebook("ada")),
        entry(name("Grace Hopper", 10004, "assignsubmission_file", "bakery.ipynb"),
              notebook("grace-first"), (2026, 3, 1, 9, 0, 0)),
        entry(name("Grace Hopper", 10004, "assignsubmission_file", "bakery (1).ipynb"),
              notebook("grace-second"), (2026, 3, 1, 11, 30, 0)),
        entry(name("Katherine Johnson", 10005, "assignsubmission_file", "work.zip"), work,
              (2026, 3, 1, 8, 15, 2)),
        entry(name("Stray Student", 10099, "assignsubmission_file", "bakery.ipynb"),
              notebook("stray")),
    ]


ROSTER = ("Identifier;Full name;Email address\n"
          "Participant 10001;Alan Turing;alan@example.org\n"
          f"Participant 10002;{ELODIE};elodie@example.org\n"
          "Participant 10003;Ada Lovelace;ada@example.org\n"
          "Participant 10004;Grace Hopper;grace@example.org\n"
          "Participant 10005;Katherine Johnson;katherine@example.org\n"
          "Participant 10006;Missing Person;missing@example.org\n")

MOODLE_FILES = ["10001.ipynb", "10002.ipynb", "10003.ipynb", "10004.ipynb", "10005.ipynb",
                "10099.ipynb", "manifest.json"]


def listing(folder) -> list[str]:
    return sorted(n for n in os.listdir(folder) if not n.startswith("."))


@pytest.mark.parametrize("folders", [True, False], ids=["in-folders", "flat"])
def test_a_moodle_download(tmp_path, folders):
    source = tmp_path / "moodle.zip"
    make_zip(moodle_entries(folders), source)
    roster = write_roster(tmp_path / "roster.csv", ROSTER)
    got = lms.collect(source, tmp_path / "out", roster=roster, expected_name="bakery.ipynb")
    out = tmp_path / "out"
    assert got.layout == "moodle"
    assert listing(out) == MOODLE_FILES
    assert {k: cell(out / f"{k}.ipynb") for k in ("10001", "10002", "10003", "10004", "10005",
                                                    "10099")} == {
        "10001": "alan", "10002": "elodie", "10003": "ada", "10004": "grace-second",
        "10005": "katherine", "10099": "stray"}
    sep = "/" if folders else ""
    students = by_id(manifest(out))
    assert list(students) == ["10001", "10002", "10003", "10004", "10005", "10006", "10099"]
    alan = students["10001"]
    assert alan == {
        "id": "10001", "key": "10001", "file": "10001.ipynb", "status": "collected",
        "name": "Alan Turing", "email": "alan@example.org", "lms": "moodle",
        "submitted": "2026-03-01T10:00:00+00:00", "time_source": "lms", "late": None,
        "paths": [f"Alan Turing_10001_assignfeedback_file_{sep}comments.pdf",
                  f"Alan Turing_10001_assignsubmission_file_{sep}bakery.ipynb"],
        "chosen": f"Alan Turing_10001_assignsubmission_file_{sep}bakery.ipynb",
        "choice": "bakery.ipynb: the only notebook",
        "notes": [f"ignored Alan Turing_10001_assignfeedback_file_{sep}comments.pdf: "
                  "a feedback file"],
        "in_roster": True, "sha256": hashlib.sha256(notebook("alan")).hexdigest()}
    elodie = students["10002"]
    assert elodie["name"] == ELODIE and unicodedata.is_normalized("NFC", elodie["chosen"])
    assert elodie["chosen"] == f"{ELODIE}_10002_assignsubmission_file_{sep}bakery.ipynb"
    assert elodie["submitted"] == "2026-03-01T10:00:00" and elodie["notes"] == []
    ada = students["10003"]
    assert ada["status"] == "collected" and ada["notes"] == [
        f"ignored Ada Lovelace_10003_assignsubmission_onlinetext_{sep}onlinetext.html: "
        "online text is not graded"]
    grace = students["10004"]  # uploaded bakery.ipynb again: Moodle kept both, renaming one
    assert grace["chosen"] == f"Grace Hopper_10004_assignsubmission_file_{sep}bakery (1).ipynb"
    assert grace["choice"] == (
        "bakery (1).ipynb: a copy the LMS made of bakery.ipynb when it was uploaded again; "
        "uploaded as a notebook; the latest by time stamp, then (N) suffix; not chosen: "
        f"Grace Hopper_10004_assignsubmission_file_{sep}bakery.ipynb")
    assert grace["submitted"] == "2026-03-01T11:30:00"
    katherine = students["10005"]
    assert katherine["chosen"] == (f"Katherine Johnson_10005_assignsubmission_file_{sep}work.zip"
                                   "!/work/bakery.ipynb")
    assert katherine["submitted"] == "2026-03-01T08:15:02"  # the uploaded zip's time
    assert katherine["notes"] == [f"Katherine Johnson_10005_assignsubmission_file_{sep}work.zip: "
                                  "1 file(s) that are not notebooks ignored"]
    assert students["10006"] == {
        "id": "10006", "key": "10006", "file": "", "status": "missing", "name": "Missing Person",
        "email": "missing@example.org", "lms": "moodle", "submitted": "", "time_source": "",
        "late": None, "paths": [], "chosen": "", "choice": "", "notes": ["nothing in the download"],
        "in_roster": True, "sha256": ""}
    assert students["10099"]["in_roster"] is False
    assert [dataclass_tuple(p) for p in got.problems] == [
        ("10099", f"Stray Student_10099_assignsubmission_file_{sep}bakery.ipynb",
         "id 10099 (Stray Student) is not in the roster")]
    assert [(i.path, i.reason) for i in got.ignored] == [
        (f"Alan Turing_10001_assignfeedback_file_{sep}comments.pdf", "a feedback file"),
        (f"Ada Lovelace_10003_assignsubmission_onlinetext_{sep}onlinetext.html",
         "online text is not graded")]
    assert set(got.written) == {"10001", "10002", "10003", "10004", "10005", "10099"}
    # the folder is what the batch grades: one readable entry per student, no problem
    found = intake.find_submissions(out)
    assert [(s.student, s.problem) for s in found] == [
        (k, "") for k in ("10001", "10002", "10003", "10004", "10005", "10099")]


def dataclass_tuple(problem) -> tuple:
    return problem.student, problem.path, problem.message


def test_without_an_expected_name_the_latest_upload_is_kept(tmp_path):
    source = tmp_path / "moodle.zip"
    make_zip(moodle_entries(True), source)
    got = lms.collect(source, tmp_path / "out")
    grace = got.student("10004")
    assert cell(tmp_path / "out" / "10004.ipynb") == "grace-second"
    assert grace.choice == ("bakery (1).ipynb: uploaded as a notebook; the latest by time stamp, "
                            "then (N) suffix; not chosen: "
                            "Grace Hopper_10004_assignsubmission_file_/bakery.ipynb")
    assert grace.in_roster is None and got.problems == ()


def test_legacy_zip_names_are_decoded(tmp_path):
    """Unflagged names: UTF-8 bytes read as UTF-8, others as cp437."""
    raw = make_zip([entry("Zoe XX_10011_assignsubmission_file_/bakery.ipynb", notebook("zoe")),
                    entry("JosX_10012_assignsubmission_file_/bakery.ipynb", notebook("jose"))])
    raw = legacy(raw, "Zoe XX_", "Zo\xeb X_".encode("utf-8"))  # ë in UTF-8, flag not set
    raw = legacy(raw, "JosX_", b"Jos\x82_")                    # é in cp437
    (tmp_path / "d.zip").write_bytes(raw)
    got = lms.collect(tmp_path / "d.zip", tmp_path / "out")
    assert [(s.id, s.name) for s in got.students] == [("10011", "Zoë X"), ("10012", "José")]


CANVAS = [
    entry("turingalan_201_9001_bakery.ipynb", notebook("alan")),
    entry(unicodedata.normalize("NFD", "dupréélodie_202_9002_bakery.ipynb"), notebook("elodie")),
    entry("hoppergrace_LATE_203_9003_bakery.ipynb", notebook("grace")),
    entry("lovelaceada_LATE_204_9004_bakery.ipynb", notebook("ada-first")),
    entry("lovelaceada_204_9010_bakery-1.ipynb", notebook("ada-resubmitted")),
    entry("johnsonkatherine_205_9005_work.zip",
          make_zip([entry("bakery.ipynb", notebook("katherine"))])),
    entry("noetheremmy_206_text.html", b"<p>my answer</p>"),
    entry("strangerstan_299_9099_bakery.ipynb", notebook("stan")),
]

CANVAS_ROSTER = ("ID,Student,Email\n201,\"Turing, Alan\",alan@example.org\n"
                 f"202,\"Dupré, {ELODIE.split()[0]}\",elodie@example.org\n"
                 "203,\"Hopper, Grace\",\n204,\"Lovelace, Ada\",ada@example.org\n"
                 "205,\"Johnson, Katherine\",\n206,\"Noether, Emmy\",\n207,\"Missing, Person\",\n")


def test_a_canvas_download(tmp_path):
    source = tmp_path / "submissions.zip"
    make_zip(CANVAS, source)
    roster = write_roster(tmp_path / "roster.csv", CANVAS_ROSTER, "utf-8")
    got = lms.collect(source, tmp_path / "out", roster=roster, expected_name="bakery.ipynb")
    out = tmp_path / "out"
    assert got.layout == "canvas"
    assert listing(out) == ["201.ipynb", "202.ipynb", "203.ipynb", "204.ipynb", "205.ipynb",
                            "299.ipynb", "manifest.json"]
    assert [cell(out / f"{k}.ipynb") for k in ("201", "202", "203", "204", "205", "299")] == [
        "alan", "elodie", "grace", "ada-resubmitted", "katherine", "stan"]
    students = by_id(manifest(out))
    assert {k: (s["status"], s["late"], s["name"]) for k, s in students.items()} == {
        "201": ("collected", False, "Turing, Alan"),
        "202": ("collected", False, "Dupré, Élodie"),
        "203": ("collected", True, "Hopper, Grace"),
        "204": ("collected", False, "Lovelace, Ada"),
        "205": ("collected", False, "Johnson, Katherine"),
        "206": ("problem", None, "Noether, Emmy"),
        "207": ("missing", None, "Missing, Person"),
        "299": ("collected", False, "strangerstan")}
    ada = students["204"]
    assert ada["paths"] == ["lovelaceada_204_9010_bakery-1.ipynb",
                            "lovelaceada_LATE_204_9004_bakery.ipynb"]
    assert ada["chosen"] == "lovelaceada_204_9010_bakery-1.ipynb"
    assert ada["choice"] == ("bakery-1.ipynb: a copy the LMS made of bakery.ipynb when it was "
                             "uploaded again; uploaded as a notebook; the latest by Canvas file "
                             "id, then -N suffix; not chosen: "
                             "lovelaceada_LATE_204_9004_bakery.ipynb")
    assert ada["time_source"] == "lms" and ada["submitted"] == "2026-03-01T10:00:00"
    assert ada["notes"] == ["named lovelaceada in the download",
                            "Canvas stamps zip entries when it builds the download, not at "
                            "submission: the order comes from the file ids, lateness from LATE"]
    assert students["202"]["chosen"] == "dupréélodie_202_9002_bakery.ipynb"
    assert students["205"]["chosen"] == "johnsonkatherine_205_9005_work.zip!/bakery.ipynb"
    assert students["206"]["notes"] == [
        "ignored noetheremmy_206_text.html: online text is not graded",
        "no .ipynb notebook in the submission", "named noetheremmy in the download"]
    assert [dataclass_tuple(p) for p in got.problems] == [
        ("299", "strangerstan_299_9099_bakery.ipynb", "id 299 (strangerstan) is not in the roster")]


def test_hostile_entries_are_refused_and_the_rest_is_collected(tmp_path):
    prefix = "_assignsubmission_file_/"
    deep = make_zip([entry("bakery.ipynb", notebook("deep"))])
    for level in (4, 3, 2):
        deep = make_zip([entry(f"d{level}.zip", deep)])
    bomb = b"0" * (2 * 1024**2)  # 2 MB of zeros: a few kB compressed
    entries = [
        entry(f"Alan Turing_10001{prefix}bakery.ipynb", notebook("alan")),
        entry(f"Mallory Evil_10007{prefix}../../../evil.ipynb", notebook("evil")),
        entry("/etc/cron.d/evil.ipynb", notebook("evil")),
        entry(f"Eve Link_10008{prefix}bakery.ipynb", b"/etc/passwd", mode=stat.S_IFLNK | 0o777),
        entry(f"Bomb Maker_10009{prefix}bakery.ipynb", bomb),
        entry(f"Deep Diver_10010{prefix}d1.zip", deep),
        entry(f"Nested Slip_10011{prefix}sub.zip",
              make_zip([entry("../../outside.ipynb", notebook("x")),
                        entry("ok/bakery.ipynb", notebook("nested-ok"))])),
        entry("__MACOSX/._bakery.ipynb", b"junk"),
    ]
    source = tmp_path / "hostile.zip"
    raw = make_zip(entries, source)
    assert len(raw) < 200_000
    got = lms.collect(source, tmp_path / "out", limits=SMALL)
    out = tmp_path / "out"
    assert listing(out) == ["10001.ipynb", "10011.ipynb", "manifest.json"]
    assert not (tmp_path / "evil.ipynb").exists() and not Path("/etc/cron.d/evil.ipynb").exists()
    assert cell(out / "10011.ipynb") == "nested-ok"
    assert [dataclass_tuple(p) for p in got.problems] == [
        ("10007", f"Mallory Evil_10007{prefix}../../../evil.ipynb",
         "a path with '..', refused (nothing is extracted outside the folder)"),
        ("", "/etc/cron.d/evil.ipynb",
         "an absolute path, refused (nothing is extracted outside the folder)"),
        ("10008", f"Eve Link_10008{prefix}bakery.ipynb", "a symbolic link, refused"),
        ("10009", f"Bomb Maker_10009{prefix}bakery.ipynb",
         "refused: it would inflate to 2.0 MB, over the 1.0 MB limit"),
        ("10010", f"Deep Diver_10010{prefix}d1.zip!/d2.zip!/d3.zip!/d4.zip",
         "a zip nested more than 3 levels deep is not opened"),
        ("10011", f"Nested Slip_10011{prefix}sub.zip!/../../outside.ipynb",
         "a path with '..', refused (nothing is extracted outside the folder)"),
    ]
    students = by_id(manifest(out))
    assert {k: s["status"] for k, s in students.items()} == {
        "10001": "collected", "10007": "problem", "10008": "problem", "10009": "problem",
        "10010": "problem", "10011": "collected"}
    assert students["10009"]["notes"] == [
        f"Bomb Maker_10009{prefix}bakery.ipynb refused: it would inflate to 2.0 MB, over the "
        "1.0 MB limit"]
    assert students["10010"]["notes"] == [
        f"Deep Diver_10010{prefix}d1.zip!/d2.zip!/d3.zip!/d4.zip: a zip nested more than 3 "
        "levels deep is not opened", "no .ipynb notebook in the submission"]
    assert students["10008"]["notes"] == [
        f"Eve Link_10008{prefix}bakery.ipynb: a symbolic link, refused",
        "no .ipynb notebook in the submission"]
    assert [(i.path, i.reason) for i in got.ignored] == [
        ("__MACOSX/._bakery.ipynb", "hidden or system entry")]


def test_a_member_larger_than_it_says_is_refused(tmp_path):
    """A header that understates the size: reading stops at the stated size, the CRC fails."""
    raw = make_zip([entry("Liar Liar_10020_assignsubmission_file_/bakery.ipynb",
                          b"{" + b" " * 500_000 + b"}")])
    info = zipfile.ZipFile(io.BytesIO(raw)).infolist()[0]
    size = struct.pack("<I", info.file_size)
    assert raw.count(size) == 2  # local header and central directory
    (tmp_path / "liar.zip").write_bytes(raw.replace(size, struct.pack("<I", 1000)))
    got = lms.collect(tmp_path / "liar.zip", tmp_path / "out", limits=SMALL)
    assert got.student("10020").status == "problem"
    assert [p.message for p in got.problems] == [
        "refused: it cannot be read, the zip is damaged (BadZipFile: Bad CRC-32 for file "
        "'Liar Liar_10020_assignsubmission_file_/bakery.ipynb')"]


def test_too_many_members_in_a_nested_zip(tmp_path):
    many = make_zip([entry(f"f{i}.txt", b"") for i in range(30)])
    make_zip([entry("Many Files_10030_assignsubmission_file_/many.zip", many)], tmp_path / "m.zip")
    got = lms.collect(tmp_path / "m.zip", tmp_path / "out",
                      limits=lms.Limits(max_nested_members=20))
    assert [p.message for p in got.problems] == [
        "refused: the zip has 30 entries, over the limit of 20"]


def test_a_plain_folder_passes_through(tmp_path):
    source = tmp_path / "class"
    (source / "bob" / "sub").mkdir(parents=True)
    (source / "carol").mkdir()
    (source / "dave").mkdir()
    (source / "alice.ipynb").write_bytes(notebook("alice"))
    (source / "bob" / "sub" / "anything.ipynb").write_bytes(notebook("bob"))
    (source / "carol" / "bakery.ipynb").write_bytes(notebook("carol-old"))
    (source / "carol" / "bakery-copy.ipynb").write_bytes(notebook("carol-new"))
    os.utime(source / "carol" / "bakery.ipynb", (1772359200, 1772359200))
    os.utime(source / "carol" / "bakery-copy.ipynb", (1772362800, 1772362800))
    (source / "dave" / "notes.txt").write_text("nothing")
    (source / "José.ipynb").write_bytes(notebook("jose"))
    (source / unicodedata.normalize("NFC", "Zoë.ipynb")).write_bytes(notebook("zoe-nfc"))
    (source / unicodedata.normalize("NFD", "Zoë.ipynb")).write_bytes(notebook("zoe-nfd"))
    (source / "readme.txt").write_text("hello")
    (source / "evil.ipynb").symlink_to("/etc/passwd")
    got = lms.collect(source, tmp_path / "out", expected_name="bakery.ipynb")
    out = tmp_path / "out"
    assert got.layout == "plain"
    assert listing(out) == ["Jos~C3~A9.ipynb", "alice.ipynb", "bob.ipynb", "carol.ipynb",
                            "manifest.json"]
    assert cell(out / "carol.ipynb") == "carol-old"  # the expected name beats the later copy
    students = by_id(manifest(out))
    assert {k: s["status"] for k, s in students.items()} == {
        "José": "collected", "Zoë": "problem", "alice": "collected", "bob": "collected",
        "carol": "collected", "dave": "problem", "evil": "problem"}
    assert students["José"]["file"] == "Jos~C3~A9.ipynb"
    carol = students["carol"]
    assert carol["submitted"] == "2026-03-01T10:00:00+00:00" and carol["time_source"] == "file"
    assert carol["notes"] == ["time from the file's modification time, not from the LMS (it may "
                              "be when the file was copied or extracted)"]
    assert carol["choice"].startswith("bakery.ipynb: named as expected (bakery.ipynb)")
    assert students["dave"]["notes"] == ["ignored dave/notes.txt: not a notebook",
                                         "no .ipynb notebook in the submission"]
    assert "several entries for one student" in students["Zoë"]["notes"][0]
    assert [(i.path, i.reason) for i in got.ignored] == [
        ("readme.txt", "not a notebook"), ("dave/notes.txt", "not a notebook")]
    assert ("evil", "evil.ipynb", "a symbolic link, refused") in [dataclass_tuple(p)
                                                                  for p in got.problems]


def test_a_destination_inside_the_source_is_not_collected_again(tmp_path):
    source = tmp_path / "class"
    source.mkdir()
    (source / "alice.ipynb").write_bytes(notebook("alice"))
    first = lms.collect(source, source / "collected")
    again = lms.collect(source, source / "collected")
    assert [s.id for s in first.students] == [s.id for s in again.students] == ["alice"]
    assert again.written == ()


def test_an_extracted_moodle_download_is_read_like_the_zip(tmp_path):
    source = tmp_path / "moodle.zip"
    make_zip(moodle_entries(True), source)
    with zipfile.ZipFile(source) as archive:
        archive.extractall(tmp_path / "extracted")
    from_zip = lms.collect(source, tmp_path / "a", expected_name="bakery.ipynb")
    from_folder = lms.collect(tmp_path / "extracted", tmp_path / "b", expected_name="bakery.ipynb")
    assert from_folder.layout == "moodle"
    assert [(s.id, s.sha256) for s in from_folder.students] == [
        (s.id, s.sha256) for s in from_zip.students]
    assert {s.time_source for s in from_folder.students} == {"file"}


def test_collecting_again_updates_only_what_changed(tmp_path):
    out = tmp_path / "out"
    first = tmp_path / "first.zip"
    make_zip(moodle_entries(True), first)
    lms.collect(first, out, expected_name="bakery.ipynb")
    before = {n: (out / n).stat().st_mtime_ns for n in listing(out)}
    again = lms.collect(first, out, expected_name="bakery.ipynb")
    assert again.written == () and again.removed == ()
    assert {n: (out / n).stat().st_mtime_ns for n in listing(out)} == before
    newer = [e for e in moodle_entries(True) if "Stray Student" not in e[0].filename]
    newer = [(i, notebook("alan-v2")) if i.filename.startswith("Alan Turing_10001_assignsub")
             else (i, d) for i, d in newer]
    make_zip(newer, tmp_path / "second.zip")
    third = lms.collect(tmp_path / "second.zip", out, expected_name="bakery.ipynb")
    assert third.written == ("10001",) and third.removed == ("10099",)
    assert cell(out / "10001.ipynb") == "alan-v2"
    assert "10099.ipynb" not in listing(out)
    for name in ("10002.ipynb", "10003.ipynb", "10004.ipynb", "10005.ipynb"):
        assert (out / name).stat().st_mtime_ns == before[name]
    assert [s["id"] for s in manifest(out)["students"]] == ["10001", "10002", "10003", "10004",
                                                             "10005"]
    assert lms.read_manifest(out)["layout"] == "moodle" and lms.read_manifest(tmp_path) is None


def test_a_tampered_manifest_cannot_remove_files_outside(tmp_path):
    out = tmp_path / "out"
    make_zip(CANVAS[:1], tmp_path / "c.zip")
    lms.collect(tmp_path / "c.zip", out)
    victim = tmp_path / "victim.ipynb"
    victim.write_bytes(notebook("keep me"))
    data = manifest(out)
    data["students"].append({"id": "x", "file": "../victim.ipynb"})
    (out / "manifest.json").write_text(json.dumps(data), encoding="utf-8")
    again = lms.collect(tmp_path / "c.zip", out)
    assert victim.exists() and again.removed == () and listing(out) == ["201.ipynb",
                                                                        "manifest.json"]


def test_unreadable_sources_and_foreign_destinations_raise(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        lms.collect(tmp_path / "nowhere.zip", tmp_path / "out")
    (tmp_path / "notes.txt").write_text("not a zip")
    with pytest.raises(ValueError, match="is not a zip file"):
        lms.collect(tmp_path / "notes.txt", tmp_path / "out")
    make_zip(CANVAS[:1], tmp_path / "ok.zip")
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "alice.ipynb").write_bytes(notebook("alice"))
    with pytest.raises(ValueError, match="holds files that collect did not write"):
        lms.collect(tmp_path / "ok.zip", tmp_path / "busy")
    with pytest.raises(ValueError, match="roster .* cannot be read"):
        lms.collect(tmp_path / "ok.zip", tmp_path / "out", roster=tmp_path / "none.csv")
    with pytest.raises(ValueError, match="layout must be one of"):
        lms.collect(tmp_path / "ok.zip", tmp_path / "out", layout="blackboard")


def test_roster_formats(tmp_path):
    make_zip([entry("turingalan_201_9001_bakery.ipynb", notebook("alan"))], tmp_path / "c.zip")
    for number, (text, encoding) in enumerate([
            ("201,Alan Turing,alan@example.org\n202,Ada Lovelace,\n", "utf-8"),
            ("id;name;email\r\n201;Alan Turing;alan@example.org\r\n202;Ada Lovelace;\r\n", "utf-8-sig"),
            ("Email\tName\tID\nalan@example.org\tAlan Turing\t201\n\tAda Lovelace\t202\n", "cp1252")]):
        roster = write_roster(tmp_path / f"r{number}.csv", text, encoding)
        got = lms.collect(tmp_path / "c.zip", tmp_path / f"out{number}", roster=roster)
        assert [(s.id, s.status, s.name, s.email) for s in got.students] == [
            ("201", "collected", "Alan Turing", "alan@example.org"),
            ("202", "missing", "Ada Lovelace", "")], number
        assert got.problems == ()


def test_a_roster_over_the_size_cap_is_refused_not_cut(tmp_path):
    make_zip([entry("turingalan_201_9001_bakery.ipynb", notebook("alan"))], tmp_path / "c.zip")
    roster = write_roster(tmp_path / "big.csv", "id,name,email\n201,Alan Turing,a@x.org\n")
    with open(roster, "r+b") as handle:
        handle.truncate(50 * 1024**2 + 1)  # sparse: over the 50 MB cap without writing it
    with pytest.raises(ValueError, match="over the 50.0 MB limit"):
        lms.collect(tmp_path / "c.zip", tmp_path / "out", roster=roster)
    assert not (tmp_path / "out" / "201.ipynb").exists()


def test_detect_layout():
    assert lms.detect_layout(["Ada Lovelace_12345_assignsubmission_file_/bakery.ipynb"]) == "moodle"
    assert lms.detect_layout(["Ada Lovelace_12345_assignsubmission_file_bakery.ipynb",
                              "Ada Lovelace_12345_assignsubmission_onlinetext_onlinetext.html"]) == "moodle"
    assert lms.detect_layout(["Ada Lovelace_12345_assignsubmission_file_/"]) == "moodle"
    assert lms.detect_layout(["lovelaceada_12345_67899_bakery-1.ipynb",
                              "lovelaceada_LATE_12345_67899_bakery.ipynb"]) == "canvas"
    assert lms.detect_layout(["anon_xY12z_67899_bakery.ipynb", "LATE_anon_Ab3_9_b.ipynb"]) == "canvas"
    assert lms.detect_layout(["noetheremmy_206_text.html"]) == "canvas"
    assert lms.detect_layout(["alice.ipynb", "bob/bakery.ipynb", "__MACOSX/x"]) == "plain"
    assert lms.detect_layout(["alice.ipynb", "bob.ipynb", "x_1_2_y.ipynb"]) == "plain"
    assert lms.detect_layout([]) == "plain"


def test_layout_of_a_source(tmp_path):
    make_zip(moodle_entries(False), tmp_path / "m.zip")
    make_zip(CANVAS, tmp_path / "c.zip")
    (tmp_path / "class").mkdir()
    (tmp_path / "class" / "alice.ipynb").write_bytes(notebook("alice"))
    assert [lms.layout_of(tmp_path / n) for n in ("m.zip", "c.zip", "class")] == [
        "moodle", "canvas", "plain"]
    with pytest.raises(ValueError):
        lms.layout_of(tmp_path / "missing")


def test_anonymous_canvas_ids(tmp_path):
    make_zip([entry("anon_xY12z_9001_bakery.ipynb", notebook("a")),
              entry("LATE_anon_Qw9_9002_bakery.ipynb", notebook("b"))], tmp_path / "c.zip")
    got = lms.collect(tmp_path / "c.zip", tmp_path / "out")
    assert [(s.id, s.late, s.file) for s in got.students] == [
        ("anon_Qw9", True, "anon_Qw9.ipynb"), ("anon_xY12z", False, "anon_xY12z.ipynb")]
