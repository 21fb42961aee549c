"""CSV files an LMS imports, made from a course's gradebook (:mod:`grader.gradebook`).

Both exports hold the *effective* points (manual points included) of one session
(``session=...``: one grade column, only the students graded in it) or of every session
(one column per session; a session a student has no grade in is an empty cell). Points are
written with a decimal point, at most 4 decimals and no thousands separator (``7``,
``2.5``, ``0.3333``). The course's weighted total is not exported: both LMS compute their
own totals from their own weights.

Beware of empty cells: both LMS read an empty grade as "no grade" and would remove a
grade typed into the LMS by hand for that cell. Export one session at a time
(``--session``) to touch only the students graded in it.

Every text cell (ids, names, emails, session titles) goes through
:func:`grader.text.clean_text` (no control character reaches the file) and a cell a
spreadsheet would read as a formula (starting with ``=``, ``+``, ``-``, ``@``, a tab or a
carriage return) gets a leading ``'``, which spreadsheets show as "this is text". Such a
cell is never one the LMS matches students on in practice (Canvas ids are numbers, email
addresses do not start with these characters).

Moodle (Grades > Import > CSV file)
-----------------------------------
Moodle's CSV import takes any header row: on its preview screen the instructor chooses,
under "Identify user by", which CSV column (*Map from*) matches which user field (*Map
to*: ``userid``, ``useridnumber``, ``useremail`` or ``username``), then maps each grade
column to a grade item (or "new grade item") under "Grade item mappings". A row whose
identifier matches no user aborts the whole import, so rows without the identifier are
left out (and listed in the warnings). The file is UTF-8 with a byte-order mark (Moodle
removes the mark, and the default "Encoding" of its import form, UTF-8, is right; the mark
lets a spreadsheet open the file with the right characters); the separator is a comma.

- ``identify_by="email"`` (default): the first column is ``Email address`` (the roster's
  email). Map from "Email address" to "Email address" (``useremail``). Moodle compares
  email addresses case-sensitively.
- ``identify_by="id"``: the first column is ``ID``, the gradebook's student id. Map it to
  the Moodle field holding those ids: ``userid`` (the participant id, as in
  ``user/view.php?id=...``), ``useridnumber`` (ID number) or ``username``.

Then come ``Full name`` (map it to nothing: "Ignore") and one column per session titled
``<session id> <name>`` holding its points: give the Moodle grade item the session's
points as its maximum grade.

Canvas (Grades > Import)
------------------------
Canvas's gradebook import reads the header ``Student,ID,SIS User ID,SIS Login ID,Section``
followed by one column per assignment named ``<Assignment name> (<assignment id>)``;
a first data row starting with ``Points Possible`` gives each assignment's points. Canvas
matches each row on ``ID`` (the Canvas user id, a number), then on ``SIS User ID`` or
``SIS Login ID``, then on the name in ``Student``. This export writes the gradebook's
student id in ``ID``, so the student ids must be the Canvas user ids (the ``ID`` column of
a gradebook Canvas exports); the SIS and section columns are left empty. The instructor
gives the Canvas assignment id of each session (``assignment_ids``, the number at the end
of the assignment's address ``.../courses/<course>/assignments/<id>``); a session without
one is titled by its name alone, and Canvas then matches it on the assignment's exact title
or offers to create a new assignment. The ``Points Possible`` row holds each session's
points (Canvas uses it for the assignment's points possible). The file is UTF-8 without a
byte-order mark (Canvas reads UTF-8), the separator a comma.
"""

from __future__ import annotations

import csv
import dataclasses
import io
from collections.abc import Mapping
from pathlib import Path

from grader.gradebook import Gradebook, SessionInfo
from grader.report import csv_cell, format_points, write_atomically
from grader.text import clean_text

#: The student columns of a Canvas import, in order.
CANVAS_STUDENT_COLUMNS = ("Student", "ID", "SIS User ID", "SIS Login ID", "Section")


@dataclasses.dataclass(frozen=True)
class Export:
    """A CSV file to write.

    Attributes
    ----------
    text : str
        The CSV text (without the byte-order mark).
    bom : bool
        Whether the file starts with a UTF-8 byte-order mark.
    rows : int
        Students in the file.
    warnings : tuple of str
        What the instructor should know (students left out, missing assignment ids).
    """

    text: str
    bom: bool
    rows: int
    warnings: tuple[str, ...] = ()

    def write(self, path) -> None:
        """Write the file atomically to ``path`` (see :func:`grader.report.write_atomically`)."""
        write_atomically(Path(path), ("\ufeff" if self.bom else "") + self.text)


#: A text cell: cleaned, and prefixed with ``'`` if a spreadsheet would read a formula
#: (the quoting of ``grades.csv``, :mod:`grader.report`).
text_cell = csv_cell


def points_cell(value) -> str:
    """Points as :func:`grader.report.format_points` writes them; ``""`` for no grade."""
    return "" if value is None else format_points(value)


def _csv(rows: list[list[str]]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerows(rows)
    return buffer.getvalue()


def _columns(book: Gradebook, session: str | None) -> tuple[list[SessionInfo], list[dict]]:
    """The exported sessions and, per student with a grade, ``{student, name, email, points}``."""
    if session is not None:
        info = book.session(session)
        rows = [{"student": r.student, "name": r.name, "email": r.email,
                 "points": {info.session_id: r.total}}
                for r in book.session_table(info.session_id) if r.total is not None]
        return [info], rows
    table = book.course_table()
    rows = [{"student": r.student, "name": r.name, "email": r.email, "points": r.points}
            for r in table.rows if any(v is not None for v in r.points.values())]
    return list(table.sessions), rows


def moodle_export(book: Gradebook, session: str | None = None, *,
                  identify_by: str = "email") -> Export:
    """The CSV file of Moodle's grade import (Grades > Import > CSV file).

    Parameters
    ----------
    book : Gradebook
    session : str, optional
        One session's id (default: every session, one column each).
    identify_by : {"email", "id"}
        The identifying first column: ``Email address`` (the roster's email) or ``ID``
        (the student id). See the module docstring for the mapping in Moodle.

    Returns
    -------
    Export
        UTF-8 with a byte-order mark; rows sorted by student id. Students without the
        identifier are left out and named in the warnings.

    Raises
    ------
    KeyError
        For an unknown session.
    ValueError
        For an unknown ``identify_by``.
    """
    if identify_by not in ("email", "id"):
        raise ValueError("identify_by must be 'email' or 'id'")
    sessions, students = _columns(book, session)
    header = ["Email address" if identify_by == "email" else "ID", "Full name",
              *(s.title for s in sessions)]
    lines, left_out = [[text_cell(c) for c in header]], []
    for row in students:
        key = row["email"] if identify_by == "email" else row["student"]
        if not key:
            left_out.append(row["student"])
            continue
        lines.append([text_cell(key), text_cell(row["name"] or row["student"]),
                      *(points_cell(row["points"][s.session_id]) for s in sessions)])
    warnings = []
    if left_out:
        warnings.append(f"{len(left_out)} student(s) without an email address left out "
                        f"(load a roster with emails, or export with the id): "
                        f"{', '.join(clean_text(s, 80) for s in left_out)}")
    return Export(_csv(lines), True, len(lines) - 1, tuple(warnings))


def canvas_export(book: Gradebook, session: str | None = None, *,
                  assignment_ids: Mapping[str, str] | None = None) -> Export:
    """The CSV file of Canvas's gradebook import (Grades > Import).

    Parameters
    ----------
    book : Gradebook
    session : str, optional
        One session's id (default: every session, one column each).
    assignment_ids : mapping, optional
        ``{session id: Canvas assignment id}`` (digits). A session without one is titled
        by its name alone (Canvas matches the title or creates an assignment).

    Returns
    -------
    Export
        UTF-8 without a byte-order mark; the header, the ``Points Possible`` row, then one
        row per student sorted by id.

    Raises
    ------
    KeyError
        For an unknown session.
    ValueError
        For an assignment id that is not a number, or one given for a session that is
        not exported.
    """
    ids = {str(k): str(v).strip() for k, v in (assignment_ids or {}).items()}
    sessions, students = _columns(book, session)
    known = {s.session_id for s in sessions}
    for sid, aid in ids.items():
        if sid not in known:
            raise ValueError(f"a Canvas assignment id is given for {clean_text(sid, 80)!r}, "
                             f"which is not exported (sessions: {', '.join(sorted(known))})")
        if not aid.isascii() or not aid.isdigit():
            raise ValueError(f"the Canvas assignment id of {sid} must be a number, "
                             f"got {clean_text(aid, 80)!r}")
    warnings = []
    titles = []
    for s in sessions:
        if s.session_id in ids:
            titles.append(f"{s.title} ({ids[s.session_id]})")
        else:
            titles.append(s.title)
            warnings.append(f"no Canvas assignment id for {s.session_id}: Canvas will match the "
                            f"title {s.title!r} or offer to create a new assignment "
                            f"(give --canvas-assignment {s.session_id}=ID)")
    blank = [""] * (len(CANVAS_STUDENT_COLUMNS) - 2)  # the SIS and section columns
    lines = [[text_cell(c) for c in (*CANVAS_STUDENT_COLUMNS, *titles)],
             ["Points Possible", "", *blank, *(points_cell(s.max_points) for s in sessions)]]
    not_numbers = []
    for row in students:
        if not (row["student"].isascii() and row["student"].isdigit()):
            not_numbers.append(row["student"])
        lines.append([text_cell(row["name"] or row["student"]), text_cell(row["student"]),
                      *blank, *(points_cell(row["points"][s.session_id]) for s in sessions)])
    if not_numbers:
        warnings.append(f"{len(not_numbers)} student id(s) are not Canvas user ids (numbers); "
                        f"Canvas will match them on the name: "
                        f"{', '.join(clean_text(s, 80) for s in not_numbers)}")
    return Export(_csv(lines), False, len(students), tuple(warnings))
