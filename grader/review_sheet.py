"""The review sheet of a question graded by hand: one page with every student's answer.

:func:`write_review_sheets` writes, for each manual question ``<qid>`` of a session,
``OUT/review/<qid>.html`` (the rubric, then every student's answer, its text escaped and its
figures inline, with a score box and a comment box, and a button that downloads the scores in
the CSV format of :mod:`grader.review`) and ``OUT/review/<qid>.csv`` (the same table to fill in
a spreadsheet). :mod:`grader.review` reads the filled file back and imports it.

Safety: everything in an answer comes from a student. Text is cleaned
(:func:`grader.text.clean_text`, line by line so that line breaks are kept), cut at
:data:`MAX_SOURCE` / :data:`MAX_OUTPUT` characters, and
HTML-escaped; an image is shown only when it is a real PNG or JPEG
(:func:`grader.manual.image_bytes`), re-encoded into a ``data:`` URL; anything else is shown as
``[image not shown]``. The page holds exactly one script, a constant of this module, and a
Content-Security-Policy that lets only that script run. Every file is written atomically.
"""

from __future__ import annotations

import base64
import csv
import hashlib
import html
import io
import re
from collections.abc import Iterable, Mapping
from pathlib import Path

from grader.intake import file_key
from grader.report import _STYLE, STATUS_WORDS, canonical_row, format_points, write_atomically
from grader.manual import image_bytes
from grader.review import (COLUMNS, MAX_ID, clean_id, column_indices, read_number,
                           read_table, cell_text, manual_questions, text_cell)
from grader.text import MAX_TEXT, clean_text

#: Characters of an answer's source shown on a page (the rest is cut, and the cut is said).
MAX_SOURCE = 20_000
#: Characters of a code cell's text outputs shown.
MAX_OUTPUT = 10_000
#: Lines of a source or an output shown.
MAX_LINES = 500
#: Characters of a rubric shown.
MAX_RUBRIC = 20_000
#: Images shown per answer.
MAX_IMAGES = 4
#: Decoded bytes of all the images of one page; later images are not shown.
MAX_PAGE_IMAGE_BYTES = 60_000_000
_LINE_BREAK = re.compile("\r\n|[\n\r\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029]")


def _as_text(value) -> str:
    """An answer's text field as one string (a notebook-style list of lines is joined)."""
    if isinstance(value, str):
        return value
    if value is None:
        return ""
    if isinstance(value, (list, tuple)):
        return "".join(part for part in value[:MAX_LINES * 4] if isinstance(part, str))
    return clean_text(value, 200)


#: The only script of a review page (a constant: no data of any student is in it). It
#: reads the scores from the page and downloads them in the format of :data:`COLUMNS`.
_SCRIPT = r"""
(function () {
  "use strict";
  var sheet = document.getElementById("sheet");
  var answers = Array.prototype.slice.call(sheet.querySelectorAll("section.answer"));
  var status = document.getElementById("status");
  var dirty = false;
  function quote(text) {
    text = String(text);
    return /[",\r\n]/.test(text) ? '"' + text.replace(/"/g, '""') + '"' : text;
  }
  function cell(text) {
    text = String(text);
    return quote(/^[=+\-@\t\r']/.test(text) ? "'" + text : text);
  }
  function check() {
    var scored = 0, bad = 0;
    answers.forEach(function (answer) {
      var input = answer.querySelector("input.points");
      var ok = input.checkValidity();
      answer.classList.toggle("bad", !ok);
      if (!ok) { bad += 1; } else if (input.value !== "") { scored += 1; }
    });
    status.textContent = scored + " of " + answers.length + " scored" +
      (bad ? "; " + bad + " invalid (marked in red): fix them to download" : "");
    return bad;
  }
  sheet.addEventListener("input", function () { dirty = true; check(); });
  document.getElementById("download").addEventListener("click", function () {
    if (check()) { return; }
    var data = sheet.dataset;
    var lines = ["session,question,student,name,points,max,comment"];
    answers.forEach(function (answer) {
      var points = answer.querySelector("input.points").value;
      var comment = answer.querySelector("textarea.comment").value;
      lines.push([data.session, data.question, answer.dataset.student, answer.dataset.name,
                  points, data.max].map(quote).concat([cell(comment)]).join(","));
    });
    var blob = new Blob([lines.join("\n") + "\n"], {type: "text/csv;charset=utf-8"});
    var link = document.createElement("a");
    link.href = URL.createObjectURL(blob);
    link.download = data.file;
    document.body.appendChild(link);
    link.click();
    link.remove();
    setTimeout(function () { URL.revokeObjectURL(link.href); }, 60000);
    dirty = false;
  });
  window.addEventListener("beforeunload", function (event) {
    if (dirty) { event.preventDefault(); event.returnValue = ""; }
  });
  check();
})();
"""
_SCRIPT_HASH = base64.b64encode(hashlib.sha256(_SCRIPT.encode("utf-8")).digest()).decode("ascii")
#: Only the page's own script runs, only ``data:`` images load, nothing is fetched or sent.
_POLICY = (f"default-src 'none'; script-src 'sha256-{_SCRIPT_HASH}'; style-src 'unsafe-inline'; "
           "img-src data:; base-uri 'none'; form-action 'none'")
_REVIEW_STYLE = """<style>
body { max-width: 72rem; }
pre.text { white-space: pre-wrap; overflow-wrap: anywhere; background: #f6f6f6; border: 1px solid #ddd;
  padding: .5rem; max-height: 40rem; overflow: auto; }
pre.output { background: #fff; border-left: 4px solid #bbb; }
.rubric { background: #fdf6e0; border: 1px solid #e0d2a0; padding: .2rem 1rem; }
.bar { position: sticky; top: 0; background: #fff; padding: .6rem 0; border-bottom: 1px solid #bbb; }
section.answer { border-top: 2px solid #888; margin-top: 1.5rem; }
section.answer h2 { font-size: 1.1rem; } .name { font-weight: normal; color: #444; }
.score { display: flex; flex-wrap: wrap; gap: 1rem; align-items: center; background: #eef3fb;
  padding: .6rem; } .score label { display: inline-flex; gap: .4rem; align-items: center; }
.score textarea { width: 38rem; max-width: 100%; }
section.bad .score { background: #fbeaea; } section.bad input.points { outline: 3px solid #c00; }
img.figure { display: block; max-width: 100%; height: auto; margin: .5rem 0; border: 1px solid #ddd; }
.note { color: #555; font-style: italic; }
</style>"""


# --------------------------------------------------------------------------- plain data

def _lines_html(text, limit: int, css: str) -> str:
    """``text`` as an escaped ``<pre>`` block, line breaks kept, cut at ``limit`` characters
    and :data:`MAX_LINES` lines (the cut is said below it)."""
    text = _as_text(text)
    total = len(text)
    lines = _LINE_BREAK.split(text[:limit])
    cut = total > limit or len(lines) > MAX_LINES
    shown = "\n".join(html.escape(clean_text(line.expandtabs(4), None))
                      for line in lines[:MAX_LINES])
    out = f'<pre class="{css}">{shown}</pre>'
    if cut:
        out += (f'<p class="note">[cut: {total:,} characters in all; the first '
                f"{min(total, limit):,} characters and at most {MAX_LINES} lines are shown]</p>")
    return out


def _image(image) -> tuple[str, bytes] | str:
    """``(mime, bytes)`` of a showable image, or the reason it is not shown."""
    if not isinstance(image, dict):
        return "not an image"
    mime = image.get("mime")
    found = image_bytes(mime, image.get("data"))
    return (mime, found) if isinstance(found, bytes) else found


def _images_html(images, budget: list[int]) -> str:
    if images is None:
        return ""
    if not isinstance(images, list):
        return '<p class="note">[image not shown: not a list of images]</p>'
    parts = []
    for number, image in enumerate(images[:MAX_IMAGES], 1):
        found = _image(image)
        if isinstance(found, tuple) and len(found[1]) > budget[0]:
            found = "the page holds too many images already"
        if isinstance(found, str):
            parts.append(f'<p class="note">[image not shown: {html.escape(found)}]</p>')
            continue
        mime, raw = found
        budget[0] -= len(raw)
        parts.append(f'<img class="figure" alt="figure {number}" '
                     f'src="data:{mime};base64,{base64.b64encode(raw).decode("ascii")}">')
    if len(images) > MAX_IMAGES:
        parts.append(f'<p class="note">[image not shown: {len(images) - MAX_IMAGES} more '
                     f"images than the {MAX_IMAGES} shown]</p>")
    return "\n".join(parts)


def _answer_html(raw: dict, canonical: dict, qid: str, budget: list[int]) -> str:
    """The answer of one row to question ``qid``, as HTML."""
    answers = raw.get("answers")
    if not isinstance(answers, dict):
        status = canonical["status"] or "unknown"
        words = STATUS_WORDS.get(status)
        text = f"no answer (status: {status}" + (f", {words}" if words else "") + ")"
        out = f'<p class="note">{html.escape(text)}</p>'
        if canonical["message"]:
            out += f'<p class="note">{html.escape(canonical["message"])}</p>'
        return out
    answer = answers.get(qid)
    if answer is None or (isinstance(answer, dict) and answer.get("missing")):
        return (f'<p class="note">no answer: the notebook has no cell for question '
                f"{html.escape(clean_text(qid, 80))}</p>")
    if not isinstance(answer, dict):
        return '<p class="note">[the answer could not be read]</p>'
    kind = answer.get("cell_type")
    kind = kind if kind in ("markdown", "code") else "unknown"
    parts = [f'<p class="note">{kind} cell</p>', _lines_html(answer.get("source"), MAX_SOURCE, "text")]
    output = _as_text(answer.get("text"))
    if output:
        parts.append('<p class="note">text output</p>')
        parts.append(_lines_html(output, MAX_OUTPUT, "text output"))
    parts.append(_images_html(answer.get("images"), budget))
    return "\n".join(p for p in parts if p)


def _entries(session, rows, names) -> list[tuple[str, str, dict, dict]]:
    """``(student, name, raw row, canonical row)`` of each usable row, sorted by student.

    Rows that are not dicts, have no student id or belong to another session are left out;
    of rows whose cleaned ids are equal, the first in sorted order is kept.
    """
    names = names if isinstance(names, Mapping) else {}
    found = []
    for raw in rows or []:
        if not isinstance(raw, dict):
            continue
        if raw.get("session") is not None and clean_text(raw.get("session"), MAX_ID) != \
                clean_text(session.session_id, MAX_ID):
            continue
        canonical = canonical_row(session, raw)
        student = clean_id(raw.get("student", ""))
        if not student:
            continue
        given = raw.get("student")
        name = names.get(given) if isinstance(given, str) else None
        if name is None:
            name = names.get(student)
        found.append((student, clean_id("" if name is None else name), raw, canonical))
    found.sort(key=lambda e: (e[0], e[3]["key"]))
    out, seen = [], set()
    for entry in found:
        if entry[0] not in seen:
            seen.add(entry[0])
            out.append(entry)
    return out


# --------------------------------------------------------------------------- reading CSV

def _filled(path, sid: str, qid: str) -> dict[str, tuple[str, str, str]] | None:
    """What a sheet's CSV already holds: ``{student: (name, points, comment)}`` of its rows
    for ``sid``/``qid`` (cells as written, unchecked); ``{}`` when there is no file, None
    when it exists but cannot be read as a scores file."""
    if not Path(path).exists():
        return {}
    try:
        records = read_table(path)
        column = column_indices(path, records)
    except ValueError:
        return None
    found = {}
    for _, cells in records[1:]:
        def get(col: str, cells=cells) -> str:
            index = column[col]
            return cell_text(cells[index].strip()) if index < len(cells) else ""

        if clean_id(get("session")) == sid and clean_id(get("question")) == qid and clean_id(get("student")):
            found.setdefault(clean_id(get("student")), (get("name"), get("points"), get("comment")))
    return found


# --------------------------------------------------------------------------- writing sheets

def _sheet_csv(sid: str, qid: str, qmax: str, students: list[tuple[str, str, str, str]]) -> str:
    """The CSV text of a sheet: ``students`` as ``(student, name, points, comment)``."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(COLUMNS)
    for student, name, points, comment in students:
        writer.writerow([text_cell(sid), text_cell(qid), text_cell(student), text_cell(name), text_cell(points),
                         qmax, text_cell(comment)])
    return buffer.getvalue()


def _sheet_html(session, question, entries, filled: dict) -> str:
    """The review page of one manual question (``entries`` from :func:`_entries`)."""
    sid, qid = clean_text(session.session_id, MAX_ID), clean_text(question.id, MAX_ID)
    qmax = format_points(question.points)
    title = f"Session {sid} ({clean_text(session.name, MAX_ID)}): question {qid}, graded by hand"
    rubric = getattr(question, "rubric", None)
    budget = [MAX_PAGE_IMAGE_BYTES]
    parts = [f"<h1>{html.escape(title)}</h1>",
             '<div class="rubric"><h2>Rubric</h2>'
             + (_lines_html(rubric, MAX_RUBRIC, "text") if rubric else
                '<p class="note">(the session gives no rubric)</p>') + "</div>",
             f"<p>Score each answer from 0 to {qmax} (leave the box empty for an answer not "
             "scored yet), then download the scores and import them with <code>python -m "
             "grader review import FILE --gradebook DB --who NAME</code>. Or fill "
             f"<code>review/{html.escape(file_key(qid))}.csv</code> in a spreadsheet instead.</p>",
             '<div class="bar"><button type="button" id="download">Download the scores (CSV)'
             '</button> <span id="status" role="status"></span></div>',
             f'<div id="sheet" data-session="{html.escape(text_cell(sid))}" '
             f'data-question="{html.escape(text_cell(qid))}" data-max="{qmax}" '
             f'data-file="{html.escape(file_key(sid) + "-" + file_key(qid))}-scores.csv">']
    if not entries:
        parts.append('<p class="note">No submissions.</p>')
    for student, name, raw, canonical in entries:
        _, points, comment = filled.get(student, ("", "", ""))
        number = read_number(points) if points else None
        value = format_points(number) if number is not None and 0 <= number <= float(question.points) else ""
        label = html.escape(student)
        parts.append(
            f'<section class="answer" id="s-{file_key(student)}" '
            f'data-student="{html.escape(text_cell(student))}" data-name="{html.escape(text_cell(name))}">'
            f"<h2>{label}" + (f' <span class="name">{html.escape(name)}</span>' if name else "")
            + "</h2>\n" + _answer_html(raw, canonical, question.id, budget) + "\n"
            f'<div class="score"><label>Points <input type="number" class="points" min="0" '
            f'max="{qmax}" step="any" value="{value}"></label> / {qmax}'
            f'<label>Comment <textarea class="comment" rows="2">'
            f"{html.escape(clean_text(comment, MAX_TEXT))}</textarea></label></div></section>")
    parts.append("</div>")
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta http-equiv="Content-Security-Policy" content="{_POLICY}">'
            f"<title>{html.escape(title)}</title>{_STYLE}{_REVIEW_STYLE}</head>"
            "<body>\n" + "\n".join(parts) + f"\n<script>{_SCRIPT}</script>\n</body></html>\n")


def write_review_sheets(session, rows: Iterable, out, names: Mapping | None = None, *,
                        problems: list | None = None) -> list[Path]:
    """Write ``out/review/<qid>.html`` and ``out/review/<qid>.csv`` for each manual question.

    Parameters
    ----------
    session : grader.authoring.Session
        Its questions of kind ``"manual"`` get a sheet (none: nothing is written).
    rows : iterable of dict
        Result rows (``grader.batch.result_row``) with their ``"answers"``; any content,
        however hostile, is shown safely (see the module docstring). Rows that are not
        dicts, have no student id or are of another session are left out.
    out : path-like
        The batch's output folder.
    names : mapping, optional
        ``{student id: display name}`` for the ``name`` column and the page.
    problems : list, optional
        Gets one message per CSV file left as it was (see below).

    Returns
    -------
    list of pathlib.Path
        The files written, page then CSV for each question in notebook order.

    Notes
    -----
    Students are sorted by id. When ``<qid>.csv`` already exists, the points, comments (and
    names, when ``names`` does not give one) filled in it are kept for the students still
    listed, rows of students no longer listed that hold points or a comment are kept at the
    end, and the page's boxes start with those values; a CSV that cannot be read as a
    scores file is left untouched (and not listed), so rewriting the sheets never loses a
    reviewer's work. Files are written atomically; an ``OSError`` of the folder is raised.
    """
    questions = manual_questions(session)
    if not questions:
        return []
    folder = Path(out) / "review"
    entries = _entries(session, list(rows or []), names)
    sid = clean_id(session.session_id)
    written = []
    for question in questions:
        qid, key = clean_id(question.id), file_key(question.id)
        page, sheet = folder / f"{key}.html", folder / f"{key}.csv"
        filled = _filled(sheet, sid, qid)
        write_atomically(page, _sheet_html(session, question, entries, filled or {}))
        written.append(page)
        if filled is None:
            if problems is not None:
                problems.append(f"{sheet} was kept as it is: it cannot be read as a scores file "
                                f"(header {','.join(COLUMNS)})")
            continue
        listed, kept = [], dict(filled)
        for student, name, _, _ in entries:
            old_name, points, comment = kept.pop(student, ("", "", ""))
            listed.append((student, name or old_name, points, comment))
        listed += [(student, name, points, comment)
                   for student, (name, points, comment) in sorted(kept.items())
                   if points.strip() or comment.strip()]
        write_atomically(sheet, _sheet_csv(sid, qid, format_points(question.points), listed))
        written.append(sheet)
    return written


# --------------------------------------------------------------------------- importing
