"""Collect an LMS "download all submissions" into a plain submissions folder, with a manifest.

:func:`collect` turns a Moodle or Canvas download (the ``.zip`` itself, or that zip already
extracted into a folder) or a plain submissions folder into the folder the batch grades
(:mod:`grader.batch`): one ``<key>.ipynb`` per student, where the key is
:func:`grader.intake.file_key` of the student's LMS id, and ``manifest.json`` saying who
each file is, when it was handed in, where it came from and what was chosen or refused.

Layouts
-------
Names are matched after decoding (see *Names* below), with ``\\`` read as ``/``.

**Moodle** (``"moodle"``), "Download all submissions" of an assignment (``mod/assign``):

- with "Download submissions in folders" (the default since Moodle 3.1):
  ``<Full Name>_<participant id>_assignsubmission_file_/<path>/<file>``;
- without it: ``<Full Name>_<participant id>_assignsubmission_file_<file>``.

``<Full Name>`` holds no ``_`` (Moodle writes each ``_`` of the name as a space; a team
submission puts ``<group>-`` first; blind marking writes ``Participant``); ``<participant
id>`` is digits: it is Moodle's per-assignment *participant number* (the "Participant
12345" of the grading worksheet), not the user id, and it is the student's id here.
``..._assignsubmission_onlinetext_...`` (online text), any other ``assignsubmission_<type>``
and ``..._assignfeedback_<type>_...`` (feedback files) are ignored with a reason. The
submission time is the zip entry's time stamp (source ``"lms"``); Moodle puts only the
current attempt in a download, so a resubmission replaces the earlier one by the next
download. Lateness is not in the download (``late`` is ``None``).

**Canvas** (``"canvas"``), "Download Submissions" of an assignment, a flat zip of
``<name>_<user id>_<file id>_<file>`` and, for a late submission,
``<name>_LATE_<user id>_<file id>_<file>``; anonymous grading gives
``anon_<anonymous id>_<file id>_<file>`` (``LATE_anon_...`` when late). ``<name>`` is the
student's sortable name in lower case without spaces or punctuation (``Lovelace, Ada``
gives ``lovelaceada``); the id is the user id (or ``anon_<anonymous id>``). Online text
and URL submissions, ``<name>[_LATE]_<user id>_text.html`` and ``..._link.html``, are
ignored with a reason. When a file of the same name was uploaded before, Canvas names the new one
``<stem>-1.ipynb``, ``<stem>-2.ipynb``: such a file counts as the resubmission of
``<stem>.ipynb``. ``late`` is ``True`` when the name has ``LATE``, else ``False``.

**Plain** (``"plain"``): ``<student>.ipynb`` or ``<student>/<any path>/<file>.ipynb``,
as :mod:`grader.intake` reads a folder; the id is the file stem or the folder name. Two
top-level entries giving the same id (a file and a folder, a name in NFC and NFD) are
refused, as by the intake.

In every layout a ``.zip`` file among a student's files is opened and searched for
notebooks (bounded, see *Safety*); hidden entries (``.name``) and ``__MACOSX`` are ignored.

Rules
-----
- **Choice.** When a student has several candidate notebooks, the one kept is the first by:
  (1) its name, compared without case after NFC: the ``expected_name`` (``bakery.ipynb``)
  first, with the copies an LMS makes of it when the same name is uploaded again
  (Canvas's ``bakery-1.ipynb``, Moodle's ``bakery (1).ipynb``: the student handed it in
  again, so the latest of them is wanted), then any other notebook (with no
  ``expected_name`` every notebook is in the first group); (2) a notebook uploaded as such
  before one found inside an uploaded zip; (3) the latest: for Canvas the highest file id
  (Canvas ids grow with time), then the highest ``-N``; for Moodle the latest zip time
  stamp, then the highest ``(N)``; for a plain layout the latest time stamp; (4) the path.
  The manifest's ``choice`` says which was kept, why, and which were not. A candidate that
  cannot be read (a zip bomb, a corrupt member) is skipped with a problem, and the next one
  is taken.
- **Time.** ``submitted`` is ISO 8601 with ``time_source``: ``"lms"`` when read from the
  download's zip entry (the Info-ZIP extended time stamp, in UTC, when the entry has one;
  otherwise the MS-DOS time, which has no time zone: the server's local time, written
  without offset); ``"file"`` for a folder source (the file's modification time, which an
  unzip tool may or may not have kept: a note warns of it). A notebook found in a nested zip
  gets the time of the uploaded zip.
- **Roster** (optional CSV: ``id``, ``name``, ``email``; a header row, a UTF-8 byte-order
  mark, ``;``, ``,`` or tab delimiters are accepted; without a header the columns are in
  that order; ``Participant 12345`` reads as ``12345``): students of the roster with nothing
  collected get ``status: "missing"``; a submission whose id is not in the roster is
  collected, with ``in_roster: false`` and a problem. The roster's name and email go into
  the manifest.
- **Never raise for an entry.** A bad entry becomes an ignored entry, a note or a problem.
  ``ValueError`` (with a clear message) is raised only when the source is missing, is
  neither a folder nor a zip file or cannot be read, when the roster cannot be read, or when
  ``dest`` is not a folder collect can write into (a file, or a non-empty folder that is not
  an earlier collection: collect never mixes its files with others).
- **Idempotent.** A notebook is written (atomically) only when its bytes changed, the
  manifest only when its content changed, and the notebooks of an earlier collection whose
  student is gone are removed: collecting a newer download into the same ``dest`` touches
  only what changed, and the batch, whose job keys hash the bytes, regrades only that.

Manifest
--------
``dest/manifest.json`` (UTF-8, keys sorted, rewritten only when it changes) holds
``{"schema": 1, "layout": ..., "students": [...], "ignored": [{"path", "reason"}],
"problems": [{"student", "path", "message"}]}``; each student is :meth:`Student.to_dict`:
``id``, ``key``, ``file`` (``<key>.ipynb``, or "" when nothing was written), ``status``
(``collected``, ``problem``, ``missing``), ``name``, ``email``, ``lms``, ``submitted``,
``time_source``, ``late``, ``paths`` (every entry of the student in the download),
``chosen``, ``choice``, ``notes``, ``in_roster`` and ``sha256``. Paths inside a nested zip
are written ``outer.zip!/inner/path``. :func:`read_manifest` reads it back.

Safety
------
Nothing is extracted: only the chosen notebook's bytes are written, under a name made by
:func:`grader.intake.file_key`, so no entry name can place a file outside ``dest``. Entries
with an absolute name (``/x``, ``C:\\x``) or a ``..`` component, symbolic links and other
non-regular entries, and encrypted entries are refused (a problem). Members are read with a
cap: a notebook over ``Limits.max_bytes`` (declared or once inflated) and a nested zip over
``Limits.max_archive_bytes`` are refused; so are a nested zip that would bring one
student's nested entries past ``Limits.max_nested_members``, a zip nested more than
``Limits.max_depth`` levels deep, and any read past ``Limits.max_student_bytes`` for one
student (each a problem). A zip download of more than ``Limits.max_members`` entries is
refused whole (``ValueError``); a folder source is listed up to that many entries, then a
problem says the rest was not looked at. The entry count of every archive is read from its
end record before the archive is parsed, so a huge central directory is never loaded.
The reading itself (entries, names, times, capped reads) is :mod:`grader.lms_entries`.

Names
-----
A zip entry flagged UTF-8 (bit 11) is read as UTF-8; a legacy name is read from its Info-ZIP
Unicode path field when it has a valid one, else as UTF-8 when its bytes are valid UTF-8
(many tools omit the flag), else as cp437 (the zip specification's default). File names
of a folder source are decoded as :func:`grader.intake.display_name` does. Every name is
then put in NFC form and cleaned of control characters (:func:`grader.text.clean_text`).

What was checked, and what is assumed
-------------------------------------
Checked against the LMS sources (read with the project's search tool): Moodle's
``mod/assign/locallib.php`` (``download_submissions``) builds the prefix as
``clean_filename(str_replace('_', ' ', <group>- <fullname>) . '_' . <unique id for the
user>)`` and adds ``_<subtype>_<type>_`` then ``<filepath><filename>`` (folders) or
``<filename>`` (no folders); the folders option is the ``assign_downloadasfolders`` user
preference, on by default. Canvas's ``lib/content_zipper.rb`` builds
``[<sortable name, lower case>, "LATE" if late, <user id> or "anon_<anonymous id>"]``
joined with ``_``, stripped of non-word characters, then ``_<attachment id>_<display
name>``; ``Attachment.make_unique_filename`` adds ``-1``, ``-2`` before the extension.
Assumed, not checked: that Moodle's online text file is ``onlinetext.html``; that Moodle's
zip entry times are the times its file store received the bytes (so about the upload time)
and that its copy suffix ``(N)`` grows with later uploads; that Canvas attachment ids grow
with time; that Canvas stamps zip entries when it builds the zip (so its times say little:
order and lateness come from the ids and ``LATE``, and a note says so).
"""

from __future__ import annotations

import csv
import dataclasses
import datetime as dt
import fcntl
import hashlib
import io
import json
import os
import re
import stat
import unicodedata
from pathlib import Path

from grader.intake import MAX_BYTES, display_name, file_key
from grader.lms_entries import (_DRIVE, _Budget, _folder_items, _hidden, _is_notebook, _is_zip,
                                _iso, _Item, _nfc, _open_zip, _order, _read_regular, _Refused,
                                _zip_items)

#: Version of the manifest layout.
MANIFEST_SCHEMA = 1
#: Name of the manifest in the collected folder.
MANIFEST = "manifest.json"
#: Layouts :func:`detect_layout` tells apart.
LAYOUTS = ("moodle", "canvas", "plain")

_LOCK = ".collect.lock"
_MOODLE = re.compile(r"^(?P<name>[^_/]*)_(?P<id>\d+)_(?P<area>assignsubmission|assignfeedback)_"
                     r"(?P<plugin>[A-Za-z0-9]+)_(?P<rest>.*)$", re.S)
_CANVAS = re.compile(r"^(?P<name>[^/]*?)(?P<late>_LATE)?_(?P<id>\d+)_(?P<file_id>\d+)_(?P<rest>[^/]+)$",
                     re.S)
_CANVAS_ANON = re.compile(r"^(?P<late>LATE_)?(?P<id>anon_[A-Za-z0-9]+)_(?P<file_id>\d+)_(?P<rest>[^/]+)$",
                          re.S)
_CANVAS_TEXT = re.compile(r"^(?:(?P<name>[^/]*?)(?P<late>_LATE)?_(?P<id>\d+)|(?P<anon_late>LATE_)?"
                          r"(?P<anon>anon_[A-Za-z0-9]+))_(?P<kind>text|link)\.html$", re.S)
_CANVAS_COPY = re.compile(r"^(?P<stem>.*)-(?P<n>\d+)(?P<ext>\.[^.]*)$", re.S)
_MOODLE_COPY = re.compile(r"^(?P<stem>.*) \((?P<n>\d+)\)(?P<ext>\.[^.]*)$", re.S)
_PARTICIPANT = re.compile(r"^participant\s*(\d+)$", re.I)
_ID_HEADERS = {"id", "identifier", "participant", "user id", "userid", "student id", "canvas id"}
_NAME_HEADERS = {"name", "full name", "fullname", "student", "student name", "display name"}
_EMAIL_HEADERS = {"email", "email address", "e-mail", "mail"}


@dataclasses.dataclass(frozen=True)
class Limits:
    """Bounds of one :func:`collect` (see the module docstring, *Safety*).

    Attributes
    ----------
    max_bytes : int
        Largest notebook, in bytes (declared or inflated); the intake's own cap by default.
    max_archive_bytes : int
        Largest nested zip read into memory, in bytes.
    max_members : int
        Most entries of the download (a zip's members, or a folder's entries).
    max_nested_members : int
        Most entries of the nested zips of one student, all levels together.
    max_depth : int
        Deepest nesting of zips below the download (1: a zip among a student's files).
    max_student_bytes : int
        Most bytes read (nested zips and notebooks) for one student.
    """

    max_bytes: int = MAX_BYTES
    max_archive_bytes: int = 100 * 1024**2
    max_members: int = 100_000
    max_nested_members: int = 2_000
    max_depth: int = 3
    max_student_bytes: int = 400 * 1024**2


@dataclasses.dataclass(frozen=True)
class Student:
    """One student of a collection.

    Attributes
    ----------
    id : str
        The LMS id: Moodle participant number, Canvas user id (or ``anon_...``), or the plain
        layout's file stem or folder name.
    key : str
        :func:`grader.intake.file_key` of ``id``; the notebook is ``dest/<key>.ipynb``.
    status : str
        ``"collected"`` (a notebook was written), ``"problem"`` (entries, but no usable
        notebook: see ``notes``) or ``"missing"`` (in the roster, nothing in the download).
    name : str
        Display name (the roster's when it has one, else the download's).
    email : str
        From the roster ("" if unknown).
    lms : str
        The layout: ``"moodle"``, ``"canvas"`` or ``"plain"``.
    submitted : str
        ISO 8601 time of the chosen notebook ("" if none).
    time_source : str
        ``"lms"``, ``"file"`` or "" (see the module docstring, *Rules*).
    late : bool or None
        The LMS's own late mark (Canvas), ``None`` where the download does not say.
    paths : tuple of str
        Every entry of the download that belongs to the student (as named there).
    chosen : str
        The path of the notebook kept ("" if none); inside a nested zip, ``zip!/member``.
    choice : str
        Why it was kept, and which candidates were not.
    notes : tuple of str
        Everything else worth telling (ignored entries, warnings, refusals).
    in_roster : bool or None
        Whether the id is in the roster (``None`` without a roster).
    sha256 : str
        Hash of the notebook written ("" if none).
    """

    id: str
    key: str
    status: str
    name: str = ""
    email: str = ""
    lms: str = ""
    submitted: str = ""
    time_source: str = ""
    late: bool | None = None
    paths: tuple = ()
    chosen: str = ""
    choice: str = ""
    notes: tuple = ()
    in_roster: bool | None = None
    sha256: str = ""

    @property
    def file(self) -> str:
        """The notebook's name in the collected folder ("" when nothing was written)."""
        return f"{self.key}.ipynb" if self.status == "collected" else ""

    def to_dict(self) -> dict:
        """The manifest entry of the student (plain JSON data)."""
        data = dataclasses.asdict(self)
        data["paths"] = list(self.paths)
        data["notes"] = list(self.notes)
        data["file"] = self.file
        return data


@dataclasses.dataclass(frozen=True)
class Ignored:
    """An entry of the download that is not a submission (``path``, ``reason``)."""

    path: str
    reason: str


@dataclasses.dataclass(frozen=True)
class Problem:
    """Something refused or wrong: the student it concerns ("" if none), the path, the message."""

    student: str
    path: str
    message: str


@dataclasses.dataclass(frozen=True)
class Collection:
    """What :func:`collect` did.

    Attributes
    ----------
    layout : str
        The layout used.
    dest : pathlib.Path
        The collected folder.
    students : tuple of Student
        Sorted by id; collected, problem and missing students alike.
    ignored : tuple of Ignored
        Entries that are not submissions, with the reason.
    problems : tuple of Problem
        Refused entries, unreadable candidates, unknown ids, roster problems.
    written : tuple of str
        Keys whose notebook was written by this call (new or changed).
    removed : tuple of str
        Keys whose notebook, written by an earlier collection, was removed.
    """

    layout: str
    dest: Path
    students: tuple
    ignored: tuple
    problems: tuple
    written: tuple = ()
    removed: tuple = ()

    @property
    def manifest(self) -> Path:
        """The manifest's path."""
        return self.dest / MANIFEST

    def student(self, student_id: str) -> Student:
        """The student of id ``student_id`` (``KeyError`` if there is none)."""
        for item in self.students:
            if item.id == student_id:
                return item
        raise KeyError(student_id)


# --------------------------------------------------------------------------- layouts

def _moodle_match(path: str):
    match = _MOODLE.match(path)
    if match is None:
        return None
    name = match["name"]
    return match if "/" not in name else None


def _canvas_match(path: str):
    return _CANVAS_ANON.match(path) or _CANVAS.match(path)


def detect_layout(names) -> str:
    """The layout of a download from its entry names.

    Parameters
    ----------
    names : iterable of str
        Entry paths inside the download (``/``-separated; directories may end with ``/``).

    Returns
    -------
    str
        ``"moodle"`` when some name follows Moodle's naming (and at least as many as follow
        Canvas's); ``"canvas"`` when at least half of the top-level files follow Canvas's
        naming; ``"plain"`` otherwise. Hidden entries and ``__MACOSX`` are not counted.
    """
    moodle = canvas = files = 0
    for raw in names:
        name = unicodedata.normalize("NFC", str(raw)).replace("\\", "/").lstrip("/")
        parts = [p for p in name.split("/") if p]
        if not parts or _hidden(parts):
            continue
        if _moodle_match(name):
            moodle += 1
        if len(parts) == 1 and not name.endswith("/"):
            files += 1
            if _canvas_match(parts[0]) or _CANVAS_TEXT.match(parts[0]):
                canvas += 1
    if moodle and moodle >= canvas:
        return "moodle"
    if canvas and 2 * canvas >= files:
        return "canvas"
    return "plain"


@dataclasses.dataclass
class _Claim:
    """The entries of one student before the choice."""

    id: str
    lms: str
    names: set = dataclasses.field(default_factory=set)
    tops: set = dataclasses.field(default_factory=set)
    files: list = dataclasses.field(default_factory=list)   # (item, rank data)
    paths: list = dataclasses.field(default_factory=list)
    notes: list = dataclasses.field(default_factory=list)


def _claims(items: list[_Item], layout: str, ignored: list) -> dict[str, _Claim]:
    """Group the items by student id according to ``layout``."""
    claims: dict[str, _Claim] = {}

    def claim(student: str) -> _Claim:
        if student not in claims:
            claims[student] = _Claim(student, layout)
        return claims[student]

    for item in items:
        path = "/".join(item.parts)
        if layout == "moodle":
            match = _moodle_match(path)
            if match is None:
                ignored.append(Ignored(item.label, "not named as a Moodle submission"))
                continue
            entry = claim(match["id"])
            entry.paths.append(item.label)
            entry.names.add(match["name"].strip())
            kind = f"{match['area']}_{match['plugin']}"
            if kind != "assignsubmission_file":
                why = ("online text is not graded" if kind == "assignsubmission_onlinetext"
                       else "a feedback file" if match["area"] == "assignfeedback"
                       else f"not a file submission ({kind})")
                ignored.append(Ignored(item.label, why))
                entry.notes.append(f"ignored {item.label}: {why}")
                continue
            rest = match["rest"].lstrip("/")
            if not rest:
                ignored.append(Ignored(item.label, "no file name"))
                continue
            entry.files.append((item, rest.split("/"), None, None))
        elif layout == "canvas":
            if len(item.parts) != 1:
                ignored.append(Ignored(item.label, "not named as a Canvas submission (in a folder)"))
                continue
            match = _canvas_match(path)
            text = _CANVAS_TEXT.match(path) if match is None else None
            if text is not None:
                entry = claim(text["id"] or text["anon"])
                entry.paths.append(item.label)
                if text["name"]:
                    entry.names.add(text["name"])
                why = ("online text is not graded" if text["kind"] == "text"
                       else "a URL submission is not graded")
                ignored.append(Ignored(item.label, why))
                entry.notes.append(f"ignored {item.label}: {why}")
                continue
            if match is None:
                ignored.append(Ignored(item.label, "not named as a Canvas submission"))
                continue
            entry = claim(match["id"])
            entry.paths.append(item.label)
            if "name" in match.re.groupindex:
                entry.names.add(match["name"])
            late = bool(match["late"])
            entry.files.append((item, [match["rest"]], int(match["file_id"]), late))
        else:
            top = item.parts[0]
            if len(item.parts) == 1:
                if not _is_notebook(top):
                    ignored.append(Ignored(item.label, "not a notebook"))
                    continue
                student = top[:-len(".ipynb")]
            else:
                student = top
            entry = claim(student)
            entry.paths.append(item.label)
            entry.tops.add(item.top)
            entry.files.append((item, item.parts[1:] or item.parts, None, None))
    return claims


# --------------------------------------------------------------------------- choice

@dataclasses.dataclass
class _Candidate:
    """A notebook a student might have meant, with what orders it."""

    item: _Item
    filename: str
    tier: int
    nested: bool
    file_id: int
    copy: int
    time: dt.datetime | None
    late: bool | None

    def sort_key(self, layout: str) -> tuple:
        """Best first (see the module docstring, *Rules*)."""
        if layout == "canvas":
            latest = (-self.file_id, -self.copy, -_order(self.time))
        else:
            latest = (-_order(self.time), -self.copy)
        return (self.tier, self.nested) + latest + (self.item.label,)


def _tier(name: str, expected: str | None, layout: str) -> tuple[int, int]:
    """(name group, copy number) of a notebook's file name (see the module docstring)."""
    folded = unicodedata.normalize("NFC", name).casefold()
    canvas = _CANVAS_COPY.match(folded) if layout == "canvas" else None
    moodle = _MOODLE_COPY.match(folded)
    copy = int(canvas["n"]) if canvas else int(moodle["n"]) if moodle else 0
    if expected is None:
        return 0, copy
    want = unicodedata.normalize("NFC", expected).casefold()
    # A copy LMS made of the expected name on a new upload (Canvas "-N", Moodle " (N)") is
    # the same notebook handed in again: the latest of them wins, not the first name.
    if folded == want or (canvas and canvas["stem"] + canvas["ext"] == want):
        return 0, copy
    if moodle and moodle["stem"] + moodle["ext"] == want:
        return 0, copy
    return 1, copy


def _candidates(claim: _Claim, expected: str | None, limits: Limits, budget: _Budget,
                problems: list, ignored: list) -> list[_Candidate]:
    """Every candidate notebook of a student, nested zips opened (bounded)."""
    found: list[_Candidate] = []
    queue = [(item, parts, file_id, late, False, item.time)
             for item, parts, file_id, late in claim.files]
    others: dict[str, int] = {}
    while queue:
        item, parts, file_id, late, nested, outer_time = queue.pop(0)
        name = parts[-1] if parts else item.name
        if _is_notebook(name):
            tier, copy = _tier(name, expected, claim.lms)
            found.append(_Candidate(item, name, tier, nested, file_id or 0, copy, outer_time, late))
        elif _is_zip(name):
            if item.depth + 1 > limits.max_depth:
                message = f"a zip nested more than {limits.max_depth} levels deep is not opened"
                problems.append(Problem(claim.id, item.label, message))
                claim.notes.append(f"{item.label}: {message}")
                continue
            try:
                data = item.read(limits.max_archive_bytes, budget)
                archive = _open_zip(data, budget.members, "the zip")
            except _Refused as exc:
                problems.append(Problem(claim.id, item.label, f"refused: {exc}"))
                claim.notes.append(f"{item.label} refused: {exc}")
                continue
            budget.members -= len(archive.infolist())
            refused, skipped = [], []
            inner = _zip_items(archive, item.label + "!/", item.depth + 1, refused, skipped)
            for label, why in refused:
                problems.append(Problem(claim.id, label, why))
                claim.notes.append(f"{label}: {why}")
            for member in inner:
                queue.append((member, member.parts, file_id, late, True, outer_time))
        elif nested:
            outer = item.label.rsplit("!/", 1)[0]
            others[outer] = others.get(outer, 0) + 1
        else:
            ignored.append(Ignored(item.label, "not a notebook"))
            claim.notes.append(f"ignored {item.label}: not a notebook")
    for outer, count in sorted(others.items()):
        claim.notes.append(f"{outer}: {count} file(s) that are not notebooks ignored")
    return found


def _reason(chosen: _Candidate, others: list[_Candidate], expected: str | None,
            layout: str) -> str:
    """The manifest's ``choice`` text."""
    name = chosen.filename
    if not others:
        return f"{name}: the only notebook"
    why = []
    if expected is not None:
        if chosen.tier != 0:
            why.append(f"no notebook is named {expected}")
        elif chosen.copy:
            why.append(f"a copy the LMS made of {expected} when it was uploaded again")
        else:
            why.append(f"named as expected ({expected})")
    why.append("found in an uploaded zip" if chosen.nested else "uploaded as a notebook")
    why.append("the latest by Canvas file id, then -N suffix" if layout == "canvas"
               else "the latest by time stamp, then (N) suffix")
    shown = ", ".join(o.item.label for o in others[:5])
    more = f" and {len(others) - 5} more" if len(others) > 5 else ""
    return f"{name}: {'; '.join(why)}; not chosen: {shown}{more}"


def _settle(claim: _Claim, from_zip: bool, expected: str | None, limits: Limits,
            problems: list, ignored: list, people: dict | None) -> tuple[Student, bytes | None]:
    """The record of one student and the bytes of the notebook kept (None if none)."""
    notes = claim.notes
    budget = _Budget(limits.max_nested_members, limits.max_student_bytes)
    data = None
    chosen = None
    candidates: list[_Candidate] = []
    if len(claim.tops) > 1:
        shown = ", ".join(ascii(top) for top in sorted(claim.tops)[:5])
        message = (f"several entries for one student ({shown}); keep exactly one (names that "
                   "differ only in Unicode form or text encoding count as one student)")
        problems.append(Problem(claim.id, claim.id, message))
        notes.append(message)
    else:
        candidates = sorted(_candidates(claim, expected, limits, budget, problems, ignored),
                            key=lambda c: c.sort_key(claim.lms))
        for candidate in candidates:
            try:
                data = candidate.item.read(limits.max_bytes, budget)
            except _Refused as exc:
                problems.append(Problem(claim.id, candidate.item.label, f"refused: {exc}"))
                notes.append(f"{candidate.item.label} refused: {exc}")
                continue
            chosen = candidate
            break
        if not candidates:
            notes.append("no .ipynb notebook in the submission")
    names = sorted(n for n in claim.names if n)
    name = names[0] if names else claim.id
    if len(names) > 1:
        notes.append(f"the download names this id {', '.join(names)}")
    email = ""
    in_roster = None
    if people is not None:
        in_roster = claim.id in people
        if in_roster:
            roster_name, email = people[claim.id]
            if roster_name and roster_name != name:
                if names:
                    notes.append(f"named {name} in the download")
                name = roster_name
    fields = dict(name=name, email=email, lms=claim.lms, paths=tuple(sorted(claim.paths)),
                  in_roster=in_roster)
    if chosen is None:
        return Student(claim.id, file_key(claim.id), "problem", notes=tuple(notes), **fields), None
    if from_zip:
        source = "lms"
        if claim.lms == "canvas":
            notes.append("Canvas stamps zip entries when it builds the download, not at "
                          "submission: the order comes from the file ids, lateness from LATE")
    else:
        source = "file"
        notes.append("time from the file's modification time, not from the LMS (it may be "
                     "when the file was copied or extracted)")
    others = [c for c in candidates if c is not chosen]
    return Student(claim.id, file_key(claim.id), "collected", submitted=_iso(chosen.time),
                   time_source=source, late=chosen.late if claim.lms == "canvas" else None,
                   chosen=chosen.item.label, choice=_reason(chosen, others, expected, claim.lms),
                   notes=tuple(notes), sha256=hashlib.sha256(data).hexdigest(), **fields), data


def _owner(label: str, layout: str) -> str | None:
    """The student id an entry's name gives, if any (for refused entries)."""
    path = label.replace("\\", "/").lstrip("/")
    if layout == "moodle":
        match = _moodle_match(path)
        return match["id"] if match else None
    if layout == "canvas":
        match = _canvas_match(path)
        return match["id"] if match else None
    top = path.split("/")[0]
    if not top or top in (".", "..") or _DRIVE.match(top) or label.startswith(("/", "\\")):
        return None
    return top[:-len(".ipynb")] if "/" not in path and _is_notebook(top) else top


# --------------------------------------------------------------------------- roster

def read_roster(roster) -> tuple[dict, list]:
    """``{id: (name, email)}`` and problems from a roster CSV (``ValueError`` if unreadable).

    Accepted: a header row naming the columns (id, name, email and their usual synonyms) or
    columns in that order, a byte-order mark, ``;``, ``,`` or tab delimiters, UTF-8 or
    cp1252 text, ids written ``Participant 12345`` (Moodle's worksheet).
    """
    path = Path(roster)
    try:
        raw = _read_regular(path, 50 * 1024**2)
    except _Refused as exc:
        raise ValueError(f"roster {path}: {exc}") from None
    for codec in ("utf-8-sig", "cp1252", "latin-1"):
        try:
            text = raw.decode(codec)
            break
        except UnicodeDecodeError:
            continue
    lines = text.splitlines()
    first = next((line for line in lines if line.strip()), "")
    delimiter = max((";", ",", "\t"), key=first.count) if first else ","
    rows = list(csv.reader(io.StringIO(text), delimiter=delimiter))
    rows = [row for row in rows if any(cell.strip() for cell in row)]
    columns = {"id": 0, "name": 1, "email": 2}
    if rows:
        header = [cell.strip().casefold() for cell in rows[0]]
        if any(cell in _ID_HEADERS for cell in header):
            columns = {}
            for field, names in (("id", _ID_HEADERS), ("name", _NAME_HEADERS),
                                 ("email", _EMAIL_HEADERS)):
                for index, cell in enumerate(header):
                    if cell in names and field not in columns:
                        columns[field] = index
            rows = rows[1:]
    people: dict = {}
    problems: list = []
    for number, row in enumerate(rows, start=1):
        def cell(field):
            index = columns.get(field)
            return _nfc(row[index].strip()) if index is not None and index < len(row) else ""

        ident = cell("id")
        participant = _PARTICIPANT.match(ident)
        if participant:
            ident = participant.group(1)
        if not ident:
            problems.append(Problem("", str(path), f"roster row {number} has no id; skipped"))
            continue
        if ident in people:
            problems.append(Problem(ident, str(path), f"roster row {number} repeats the id "
                                    f"{ident}; the first is kept"))
            continue
        people[ident] = (cell("name"), cell("email"))
    return people, problems


# --------------------------------------------------------------------------- dest

def read_manifest(folder) -> dict | None:
    """The manifest of a collected folder as JSON data, or ``None`` if it has none.

    Parameters
    ----------
    folder : path-like
        A folder written by :func:`collect`.

    Returns
    -------
    dict or None
        ``{"schema", "layout", "students": [...], "ignored": [...], "problems": [...]}``;
        each student as :meth:`Student.to_dict`. ``None`` if there is no readable manifest.
    """
    try:
        data = json.loads((Path(folder) / MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) and isinstance(data.get("students"), list) else None


def manifest_field(folder, key: str) -> dict[str, str]:
    """``{student id: value}`` of one text field (``"name"``, ``"submitted"``...) of the
    students of the manifest of ``folder``, where it is a non-empty string; {} without one."""
    manifest = read_manifest(folder) or {"students": []}
    return {s["id"]: s[key] for s in manifest["students"]
            if isinstance(s, dict) and isinstance(s.get("id"), str)
            and isinstance(s.get(key), str) and s[key]}


def _write_if_changed(path: Path, data: bytes) -> bool:
    """Write ``data`` to ``path`` atomically unless it already holds it; whether it wrote."""
    try:
        if path.is_file() and not path.is_symlink() and path.read_bytes() == data:
            return False
    except OSError:
        pass
    # bytes, not text: grader.report.write_atomically writes text, and a notebook that is
    # not valid UTF-8 must reach the batch (which hashes and reports it) unchanged
    temporary = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(temporary, "wb") as handle:
            handle.write(data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(temporary, path)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise
    return True


def _prepare_dest(dest: Path) -> set:
    """Check ``dest`` can be written; the notebook names an earlier collection wrote there."""
    if dest.exists() and not dest.is_dir():
        raise ValueError(f"destination {dest} is not a folder")
    dest.mkdir(parents=True, exist_ok=True)
    previous = read_manifest(dest)
    ours = set()
    if previous is not None:
        ours = {s.get("file") for s in previous["students"] if isinstance(s, dict)}
        ours = {name for name in ours if isinstance(name, str) and name.endswith(".ipynb")
                and name == os.path.basename(name) and not name.startswith(".")}
    try:
        names = [n for n in os.listdir(dest) if not n.startswith(".")]
    except OSError as exc:
        raise ValueError(f"destination {dest} cannot be listed ({exc.strerror})") from None
    foreign = sorted(n for n in names if n != MANIFEST and n not in ours)
    if foreign:
        shown = ", ".join(display_name(n) for n in foreign[:5])
        raise ValueError(f"destination {dest} holds files that collect did not write ({shown}"
                         f"{' and more' if len(foreign) > 5 else ''}): give an empty folder "
                         "or one collected before")
    return ours


# --------------------------------------------------------------------------- collect

def layout_of(source, *, limits: Limits | None = None) -> str:
    """The layout of a download or folder, from its entry names (nothing is read).

    Parameters
    ----------
    source : path-like
        A zip file or a folder, as for :func:`collect`.
    limits : Limits, optional
        Bounds of the listing (``max_members``).

    Returns
    -------
    str
        :func:`detect_layout` of the names of the files of ``source``.

    Raises
    ------
    ValueError
        For a source :func:`collect` cannot read.
    """
    limits = limits or Limits()
    items, archive = _source_items(Path(source), None, limits, [], [])
    try:
        return detect_layout("/".join(item.parts) for item in items)
    finally:
        if archive is not None:
            archive.close()


def _source_items(source: Path, dest: Path, limits: Limits, refused: list, skipped: list):
    """The items of the source and whether it is a zip (``ValueError`` if unreadable)."""
    try:
        info = os.stat(source)
    except FileNotFoundError:
        raise ValueError(f"source {source} does not exist") from None
    except OSError as exc:
        raise ValueError(f"source {source} cannot be read ({exc.strerror})") from None
    if stat.S_ISDIR(info.st_mode):
        try:
            os.listdir(source)
        except OSError as exc:
            raise ValueError(f"source folder {source} cannot be listed ({exc.strerror})") from None
        return _folder_items(source, limits.max_members, dest, refused, skipped), None
    if not stat.S_ISREG(info.st_mode):
        raise ValueError(f"source {source} is neither a folder nor a zip file")
    try:
        archive = _open_zip(source, limits.max_members, f"source {source}")
    except _Refused as exc:
        raise ValueError(str(exc)) from None
    return _zip_items(archive, "", 0, refused, skipped), archive


def collect(source, dest, *, roster=None, layout: str = "auto", expected_name: str | None = None,
            limits: Limits | None = None) -> Collection:
    """Collect the submissions of ``source`` into ``dest``: one ``<key>.ipynb`` each and a manifest.

    Parameters
    ----------
    source : path-like
        An LMS download (a ``.zip``, or that zip extracted into a folder) or a plain
        submissions folder (see the module docstring, *Layouts*).
    dest : path-like
        The folder to write: missing, empty, or written by an earlier ``collect`` (then
        only what changed is rewritten).
    roster : path-like, optional
        A CSV of the class (``id``, ``name``, ``email``): adds missing students and flags
        unknown ids.
    layout : {"auto", "moodle", "canvas", "plain"}
        The naming to read; ``"auto"`` uses :func:`detect_layout` on the entry names.
    expected_name : str, optional
        The notebook's expected file name (``"bakery.ipynb"``), preferred when a student
        has several notebooks.
    limits : Limits, optional
        Safety bounds (see :class:`Limits`).

    Returns
    -------
    Collection
        The students (collected, with a problem, missing), ignored entries and problems.
        ``dest/manifest.json`` holds the same, as JSON.

    Raises
    ------
    ValueError
        If ``source`` is missing, neither a folder nor a readable zip file; if ``roster``
        cannot be read; if ``dest`` is a file or a non-empty folder that collect did not
        write; for an unknown ``layout``. Never for an entry of the download.
    """
    if layout not in ("auto",) + LAYOUTS:
        raise ValueError(f"layout must be one of auto, {', '.join(LAYOUTS)}; got {layout!r}")
    limits = limits or Limits()
    source, dest = Path(source), Path(dest)
    people, roster_problems = read_roster(roster) if roster is not None else (None, [])
    ours = _prepare_dest(dest)
    with open(dest / _LOCK, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            refused: list = []
            skipped: list = []
            items, archive = _source_items(source, dest, limits, refused, skipped)
            try:
                return _collect_items(items, archive is not None, dest, ours, people,
                                      roster_problems, layout, expected_name, limits,
                                      refused, skipped)
            finally:
                if archive is not None:
                    archive.close()
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _collect_items(items, from_zip, dest, ours, people, roster_problems, layout, expected_name,
                   limits, refused, skipped) -> Collection:
    """The body of :func:`collect` once the source is listed and ``dest`` locked."""
    if layout == "auto":
        layout = detect_layout("/".join(item.parts) for item in items)
    ignored = [Ignored(label, why) for label, why in skipped]
    problems = list(roster_problems)
    claims = _claims(items, layout, ignored)
    for label, why in refused:
        owner = _owner(label, layout)
        if owner is not None:
            claim = claims.setdefault(owner, _Claim(owner, layout))
            claim.paths.append(label)
            claim.notes.append(f"{label}: {why}")
        problems.append(Problem(owner or "", label, why))
    students: list[Student] = []
    written: list[str] = []
    wanted: set = set()
    for student_id in sorted(claims):
        record, data = _settle(claims[student_id], from_zip, expected_name, limits, problems,
                               ignored, people)
        students.append(record)
        if data is not None:
            wanted.add(record.file)
            if _write_if_changed(dest / record.file, data):
                written.append(record.key)
        if record.in_roster is False:
            problems.append(Problem(record.id, record.paths[0] if record.paths else "",
                                    f"id {record.id} ({record.name}) is not in the roster"))
    if people is not None:
        for ident, (name, email) in sorted(people.items()):
            if ident not in claims:
                students.append(Student(ident, file_key(ident), "missing", name=name,
                                        email=email, lms=layout, in_roster=True,
                                        notes=("nothing in the download",)))
    students.sort(key=lambda s: s.id)
    removed = []
    for name in sorted(ours - wanted):
        try:
            (dest / name).unlink()
            removed.append(name[:-len(".ipynb")])
        except FileNotFoundError:
            pass
        except OSError as exc:
            problems.append(Problem("", name, f"an earlier notebook cannot be removed "
                                    f"({exc.strerror})"))
    manifest = {"schema": MANIFEST_SCHEMA, "layout": layout,
                "students": [s.to_dict() for s in students],
                "ignored": [dataclasses.asdict(i) for i in ignored],
                "problems": [dataclasses.asdict(p) for p in problems]}
    text = json.dumps(manifest, indent=1, sort_keys=True, ensure_ascii=False) + "\n"
    _write_if_changed(dest / MANIFEST, text.encode("utf-8"))
    return Collection(layout, dest, tuple(students), tuple(ignored), tuple(problems),
                      tuple(written), tuple(removed))
