"""Reports of a batch, rebuilt from the per-student results: CSV, feedback pages, summary.

- ``grades.csv``: one row per student, sorted by student id; columns ``student``, one per
  question id (points), ``penalty`` (points lost to lateness, :mod:`grader.late`; only when
  the session has a due date), ``total``, ``max``, ``status``, ``message``, and ``flags``
  (a wrong answer that is another student's variant's, :mod:`grader.variants`; only when
  some row has one).
- ``feedback/<key>.html``: points and the message of each question (with the rubric of a
  question graded by hand), and when the work was late, what it cost; ``key`` is
  :func:`grader.intake.file_key` of the row's student id (injective, so two students never
  share a page). The messages come from :mod:`grader.compare` and :mod:`grader.run`, which
  never quote a hidden input or a reference value.
- ``summary.html``: histogram of the totals and success rate per question, as embedded PNG
  images drawn with matplotlib's Agg renderer (no display needed).
- ``review/<question>.html`` and ``.csv``: the review sheets of the questions graded by hand
  (:mod:`grader.review_sheet`), when the session has any.

What is guaranteed, for any list of rows (a row may miss keys, hold numbers where text is
expected, NaN points, unknown statuses, megabytes of message): the writers never raise
because of a row. Each row is first put in a canonical form (:func:`canonical_row`) where
every text a student may control (the student id, the status, every message) has gone
through :func:`grader.text.clean_text`, so no report holds an ESC (hence no ANSI or OSC
sequence), any other C0 or C1 control character, a bidirectional override or a lone
surrogate; messages are cut at :data:`MAX_MESSAGE` characters; points that are not finite
numbers count as 0. On top of that, HTML is escaped, and a CSV cell that a spreadsheet
would read as a formula is prefixed with ``'``.

Every file is written atomically, so a killed batch never leaves a half-written report.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import math
import os
import tempfile
from collections import Counter
from pathlib import Path

from grader.intake import file_key
from grader.text import clean_text

#: Longest message kept in a report (characters).
MAX_MESSAGE = 2_000

#: Human wording of each row status.
STATUS_WORDS = {
    "ok": "graded",
    "error": "graded; some cells raised errors",
    "timeout": "graded; time ran out",
    "killed": "graded; the kernel died",
    "invalid": "not graded: the submission could not be read",
    "transient": "not graded yet: the grading machinery failed; the next run grades it",
}
_CSV_FORMULA = ("=", "+", "-", "@", "\t", "\r")


def _umask() -> int:
    """The process umask, read without changing it (Linux), else the usual 022."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o022


def write_atomically(path, text: str) -> None:
    """Write ``text`` to ``path`` so that readers see the old file or the whole new one.

    The text goes to a temporary file of the same folder (named ``.<start of the name>.*.tmp``,
    so a long name does not make it too long), is flushed to disk, then renamed over
    ``path``; the file gets the usual permissions (0666 minus the umask). The file is always
    valid UTF-8: a character UTF-8 cannot encode (a lone surrogate, say from a student's
    exception text) is written as ``?`` rather than raising.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name[:80]}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", errors="replace", newline="") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def format_points(x) -> str:
    """Points with at most 4 decimals and no trailing zeros (``2``, ``0.6667``).

    Anything that is not a finite number is shown as ``0`` (see :func:`canonical_row`).
    """
    value = round(_number(x), 4)
    return f"{value:.4f}".rstrip("0").rstrip(".") if value != int(value) else str(int(value))


def _number(x) -> float:
    """``x`` as a finite float; 0.0 for anything else (None, text, NaN, infinities)."""
    try:
        value = float(x)
    except Exception:  # TypeError, ValueError, OverflowError, or whatever __float__ raises
        return 0.0
    return value if math.isfinite(value) else 0.0


def _text(x, max_length: int | None = MAX_MESSAGE) -> str:
    return clean_text("" if x is None else x, max_length)


class _CanonicalRow(dict):
    """A row already in canonical form (so the writers do not redo it)."""


def canonical_row(session, row) -> dict:
    """``row`` in the form every report writer uses: nothing in it can break or spoof a report.

    Parameters
    ----------
    session : grader.authoring.Session
    row : dict
        A result row (``grader.batch.ROW_KEYS``); any other object counts as an empty row.

    Returns
    -------
    dict
        ``student`` (cleaned id), ``key`` (:func:`grader.intake.file_key` of the id as
        given, so distinct ids keep distinct pages), ``status`` and ``message`` (cleaned),
        ``total`` and ``max`` (finite floats), ``penalty`` (finite, 0 without one) and
        ``late`` (the lateness message, "" if none; None when the row has no lateness at
        all), and ``questions``: for every question of ``session``, ``{"points", "max",
        "message"}`` with finite points and a cleaned message ("not graded" when the row
        has none). Never raises.
    """
    if isinstance(row, _CanonicalRow):
        return row
    if not isinstance(row, dict):
        row = {}
    student = row.get("student", "")
    key = file_key(student if isinstance(student, str) else _text(student, None))
    questions = row.get("questions")
    questions = questions if isinstance(questions, dict) else {}
    items = {}
    for question in session.questions:
        item = questions.get(question.id)
        if not isinstance(item, dict):
            item = {"points": 0.0, "message": "not graded"}
        items[question.id] = {"points": _number(item.get("points")),
                              "max": _number(item.get("max", question.points)),
                              "message": _text(item.get("message", ""))}
    flags = row.get("flags") if isinstance(row.get("flags"), list) else []
    lateness = row.get("late")
    late_message = None
    if lateness is not None:
        late_message = _text(lateness.get("message", "") if isinstance(lateness, dict) else "")
    return _CanonicalRow(student=_text(student, None), key=key, status=_text(row.get("status"), 40),
                         message=_text(row.get("message")), total=_number(row.get("total")),
                         max=_number(row.get("max", session.max_points)), questions=items,
                         penalty=max(0.0, _number(row.get("penalty", 0.0))), late=late_message,
                         flags=_text("; ".join(_text(f, 300) for f in flags)),
                         variant=_variant_text(row.get("variant")))


def _variant_text(values) -> str:
    """``p = 0.2, H = 10`` for a row's variant ("" without one)."""
    if not isinstance(values, dict):
        return ""
    return _text(", ".join(f"{_text(k, 40)} = {_text(repr(v), 40)}" for k, v in values.items()))


def _canonical(session, results) -> list[dict]:
    return [canonical_row(session, row) for row in (results or [])]


def csv_cell(text) -> str:
    """A CSV cell a spreadsheet will not read as a formula (and holding no control character)."""
    text = _text(text)
    return "'" + text if text.startswith(_CSV_FORMULA) else text


def grades_csv(session, results: list[dict]) -> str:
    """Text of ``grades.csv`` for ``results`` (any order; rows are sorted by student)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    ids = list(session.ids)
    rows = _canonical(session, results)
    late = any(row["late"] is not None for row in rows)
    flags = any(row["flags"] for row in rows)
    writer.writerow([csv_cell(x) for x in ["student", *ids, *(["penalty"] if late else []),
                                           "total", "max", "status", "message",
                                           *(["flags"] if flags else [])]])
    for row in sorted(rows, key=lambda r: (r["student"], r["key"])):
        points = [format_points(row["questions"][q]["points"]) for q in ids]
        penalty = [format_points(row["penalty"])] if late else []
        writer.writerow([csv_cell(row["student"]), *points, *penalty, format_points(row["total"]),
                         format_points(row["max"]), csv_cell(row["status"]), csv_cell(row["message"]),
                         *([csv_cell(row["flags"])] if flags else [])])
    return buffer.getvalue()


_STYLE = """<style>
body { font-family: system-ui, sans-serif; max-width: 52rem; margin: 2rem auto; padding: 0 1rem; }
table { border-collapse: collapse; width: 100%; } td, th { border: 1px solid #bbb; padding: .35rem .6rem; }
th { background: #eee; text-align: left; } td.n { text-align: right; white-space: nowrap; }
.full { background: #e8f6e8; } .none { background: #fbeaea; } .part { background: #fdf6e0; }
</style>"""


def _page(title: str, body: str) -> str:
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f"<title>{html.escape(_text(title, None))}</title>{_STYLE}</head>"
            f"<body>\n{body}\n</body></html>\n")


def html_text(text, max_length: int | None = MAX_MESSAGE) -> str:
    """Cleaned (:func:`grader.text.clean_text`), then HTML-escaped text."""
    return html.escape(_text(text, max_length))


def feedback_html(session, row: dict) -> str:
    """The feedback page of one student (points and message per question); see :func:`canonical_row`."""
    row = canonical_row(session, row)
    title = (f"Session {_text(session.session_id)} ({_text(session.name)}): "
             f"feedback for {row['student']}")
    status = STATUS_WORDS.get(row["status"], row["status"])
    lines = [f"<h1>{html_text(title, None)}</h1>",
             f"<p><strong>Total: {format_points(row['total'])} / {format_points(row['max'])}</strong>"
             f" &mdash; {html_text(status)}.</p>"]
    if row["message"]:
        lines.append(f"<p>{html_text(row['message'])}</p>")
    if row["variant"]:
        lines.append(f"<p>Graded on your own parameters: {html_text(row['variant'])}.</p>")
    if row["late"]:
        cost = f" Penalty: {format_points(row['penalty'])} points." if row["penalty"] else ""
        lines.append(f"<p><strong>Late work:</strong> {html_text(row['late'])}.{cost}</p>")
    lines.append("<table><tr><th>Question</th><th>Points</th><th>Comment</th></tr>")
    for question in session.questions:
        item = row["questions"][question.id]
        got, full = item["points"], _number(question.points)
        css = "full" if got >= full else ("none" if got <= 0 else "part")
        rubric = getattr(question, "rubric", None)
        comment = html_text(item["message"]) + (
            f'<br><small style="white-space: pre-wrap">Rubric: {html_text(rubric)}</small>'
            if rubric else "")
        lines.append(f'<tr class="{css}"><td>{html_text(question.id)}</td>'
                     f'<td class="n">{format_points(got)} / {format_points(full)}</td>'
                     f"<td>{comment}</td></tr>")
    lines.append("</table>")
    return _page(title, "\n".join(lines))


def _png(figure) -> str:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100, bbox_inches="tight")
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def _charts(session, rows: list[dict]) -> tuple[str, str]:
    """The two charts of the summary, for canonical rows."""
    from matplotlib.figure import Figure

    top = max(_number(session.max_points), 1.0)
    totals = [min(max(r["total"], 0.0), top) for r in rows]
    figure = Figure(figsize=(6, 3.2))
    axes = figure.add_subplot()
    axes.hist(totals, bins=min(20, max(5, int(top) + 1)), range=(0, top), color="#4c72b0",
              edgecolor="white")
    axes.set_xlabel("total points")
    axes.set_ylabel("students")
    axes.set_title(f"Totals ({len(totals)} submissions, out of {format_points(top)})")
    histogram = _png(figure)
    graded = [r for r in rows if r["status"] != "invalid"]
    rates = [_success_rate(q.id, graded) for q in session.questions]
    figure = Figure(figsize=(6, 0.5 + 0.35 * max(1, len(rates))))
    axes = figure.add_subplot()
    axes.barh([_text(q, 40) for q in session.ids][::-1], [100 * r for r in rates][::-1],
              color="#55a868")
    axes.set_xlim(0, 100)
    axes.set_xlabel("% of graded submissions with full points")
    return histogram, _png(figure)


def _success_rate(qid: str, rows: list[dict]) -> float:
    """Share of canonical ``rows`` with full points on question ``qid``."""
    if not rows:
        return 0.0
    full = sum(1 for r in rows if r["questions"][qid]["points"] >= r["questions"][qid]["max"])
    return full / len(rows)


def summary_html(session, results: list[dict]) -> str:
    """The class summary page: status counts, histogram of totals, success per question."""
    rows = _canonical(session, results)
    histogram, success = _charts(session, rows)
    graded = [r for r in rows if r["status"] != "invalid"]
    # the known statuses in their usual order, then any other
    counts = {**dict.fromkeys(STATUS_WORDS, 0), **Counter(r["status"] for r in rows)}
    lines = [f"<h1>Session {html_text(session.session_id)} ({html_text(session.name)}): summary</h1>",
             "<p>" + ", ".join(f"{n} {html_text(s or 'without status', 40)}" for s, n in counts.items() if n)
             + "</p>",
             f'<img alt="histogram of totals" src="data:image/png;base64,{histogram}">',
             f'<img alt="success rate per question" src="data:image/png;base64,{success}">',
             "<table><tr><th>Question</th><th>Points</th><th>Full points</th><th>Mean</th></tr>"]
    for question in session.questions:
        mean = (sum(r["questions"][question.id]["points"] for r in graded) / len(graded)) if graded else 0.0
        lines.append(f"<tr><td>{html_text(question.id)}</td><td class='n'>{format_points(question.points)}</td>"
                     f"<td class='n'>{100 * _success_rate(question.id, graded):.0f}%</td>"
                     f"<td class='n'>{format_points(mean)}</td></tr>")
    lines.append("</table>")
    return _page(f"Session {session.session_id}: summary", "\n".join(lines))


def write_reports(session, results: list[dict], out) -> None:
    """Write ``grades.csv``, ``feedback/<key>.html`` and ``summary.html`` into ``out``.

    ``key`` is :func:`grader.intake.file_key` of each row's student id. Strange rows are
    shown in their canonical form (:func:`canonical_row`) and never make this raise; an
    ``OSError`` of the output folder (disk full, no permission) does.
    """
    out = Path(out)
    rows = _canonical(session, results)
    write_atomically(out / "grades.csv", grades_csv(session, rows))
    for row in rows:
        write_atomically(out / "feedback" / f"{row['key']}.html", feedback_html(session, row))
    write_atomically(out / "summary.html", summary_html(session, rows))
    if getattr(session, "manual_questions", ()):
        import sys

        from grader import review, review_sheet

        problems: list[str] = []
        review_sheet.write_review_sheets(session, results, out, review.names_of(out),
                                         problems=problems)
        for problem in problems:
            print(f"warning: {clean_text(problem)}", file=sys.stderr)
