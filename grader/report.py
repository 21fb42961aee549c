"""Reports of a batch, rebuilt from the per-student results: CSV, feedback pages, summary.

- ``grades.csv``: one row per student, sorted by student id; columns ``student``, one per
  question id (points), ``total``, ``max``, ``status``, ``message``.
- ``feedback/<student>.html``: points and the message of each question. The messages come
  from :mod:`grader.compare` and :mod:`grader.run`, which never quote a hidden input or a
  reference value; everything a student controls (their id, error class names) is escaped.
- ``summary.html``: histogram of the totals and success rate per question, as embedded PNG
  images drawn with matplotlib's Agg renderer (no display needed).

Every file is written atomically, so a killed batch never leaves a half-written report.
"""

from __future__ import annotations

import base64
import csv
import html
import io
import os
import tempfile
from pathlib import Path

from grader.intake import file_key

#: Human wording of each row status.
STATUS_WORDS = {
    "ok": "graded",
    "error": "graded; some cells raised errors",
    "timeout": "graded; time ran out",
    "killed": "graded; the kernel died",
    "invalid": "not graded: the submission could not be read",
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

    The text goes to a temporary file of the same folder, is flushed to disk, then renamed
    over ``path``; the file gets the usual permissions (0666 minus the umask).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def format_points(x: float) -> str:
    """Points with at most 4 decimals and no trailing zeros (``2``, ``0.6667``)."""
    value = round(float(x), 4)
    return f"{value:.4f}".rstrip("0").rstrip(".") if value != int(value) else str(int(value))


def _cell(text: str) -> str:
    """A CSV cell a spreadsheet will not read as a formula."""
    text = str(text).replace("\r", " ").replace("\n", " ")
    return "'" + text if text.startswith(_CSV_FORMULA) else text


def grades_csv(session, results: list[dict]) -> str:
    """Text of ``grades.csv`` for ``results`` (any order; rows are sorted by student)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    ids = list(session.ids)
    writer.writerow(["student", *ids, "total", "max", "status", "message"])
    for row in sorted(results, key=lambda r: r["student"]):
        points = [format_points(row["questions"].get(q, {}).get("points", 0.0)) for q in ids]
        writer.writerow([_cell(row["student"]), *points, format_points(row["total"]),
                         format_points(row["max"]), row["status"], _cell(row["message"])])
    return buffer.getvalue()


_STYLE = """<style>
body { font-family: system-ui, sans-serif; max-width: 52rem; margin: 2rem auto; padding: 0 1rem; }
table { border-collapse: collapse; width: 100%; } td, th { border: 1px solid #bbb; padding: .35rem .6rem; }
th { background: #eee; text-align: left; } td.n { text-align: right; white-space: nowrap; }
.full { background: #e8f6e8; } .none { background: #fbeaea; } .part { background: #fdf6e0; }
</style>"""


def _page(title: str, body: str) -> str:
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f"<title>{html.escape(title)}</title>{_STYLE}</head><body>\n{body}\n</body></html>\n")


def feedback_html(session, row: dict) -> str:
    """The feedback page of one student (points and message per question)."""
    esc = html.escape
    title = f"Session {session.session_id} ({session.name}): feedback for {row['student']}"
    lines = [f"<h1>{esc(title)}</h1>",
             f"<p><strong>Total: {format_points(row['total'])} / {format_points(row['max'])}</strong>"
             f" &mdash; {esc(STATUS_WORDS.get(row['status'], row['status']))}.</p>"]
    if row.get("message"):
        lines.append(f"<p>{esc(row['message'])}</p>")
    lines.append("<table><tr><th>Question</th><th>Points</th><th>Comment</th></tr>")
    for question in session.questions:
        item = row["questions"].get(question.id, {"points": 0.0, "message": "not graded"})
        got, full = float(item["points"]), float(question.points)
        css = "full" if got >= full else ("none" if got <= 0 else "part")
        lines.append(f'<tr class="{css}"><td>{esc(question.id)}</td>'
                     f'<td class="n">{format_points(got)} / {format_points(full)}</td>'
                     f"<td>{esc(str(item.get('message', '')))}</td></tr>")
    lines.append("</table>")
    return _page(title, "\n".join(lines))


def _png(figure) -> str:
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png", dpi=100, bbox_inches="tight")
    return base64.b64encode(buffer.getvalue()).decode("ascii")


def _charts(session, results: list[dict]) -> tuple[str, str]:
    from matplotlib.figure import Figure

    totals = [r["total"] for r in results]
    figure = Figure(figsize=(6, 3.2))
    axes = figure.add_subplot()
    top = max(float(session.max_points), 1.0)
    axes.hist(totals, bins=min(20, max(5, int(top) + 1)), range=(0, top), color="#4c72b0",
              edgecolor="white")
    axes.set_xlabel("total points")
    axes.set_ylabel("students")
    axes.set_title(f"Totals ({len(totals)} submissions, out of {format_points(top)})")
    histogram = _png(figure)
    graded = [r for r in results if r["status"] != "invalid"]
    rates = [_success_rate(q.id, graded) for q in session.questions]
    figure = Figure(figsize=(6, 0.5 + 0.35 * max(1, len(rates))))
    axes = figure.add_subplot()
    axes.barh(list(session.ids)[::-1], [100 * r for r in rates][::-1], color="#55a868")
    axes.set_xlim(0, 100)
    axes.set_xlabel("% of graded submissions with full points")
    return histogram, _png(figure)


def _success_rate(qid: str, rows: list[dict]) -> float:
    if not rows:
        return 0.0
    full = sum(1 for r in rows if r["questions"][qid]["points"] >= r["questions"][qid]["max"])
    return full / len(rows)


def summary_html(session, results: list[dict]) -> str:
    """The class summary page: status counts, histogram of totals, success per question."""
    esc = html.escape
    histogram, success = _charts(session, results)
    graded = [r for r in results if r["status"] != "invalid"]
    counts = {s: sum(1 for r in results if r["status"] == s) for s in STATUS_WORDS}
    lines = [f"<h1>Session {esc(session.session_id)} ({esc(session.name)}): summary</h1>",
             "<p>" + ", ".join(f"{n} {esc(s)}" for s, n in counts.items() if n) + "</p>",
             f'<img alt="histogram of totals" src="data:image/png;base64,{histogram}">',
             f'<img alt="success rate per question" src="data:image/png;base64,{success}">',
             "<table><tr><th>Question</th><th>Points</th><th>Full points</th><th>Mean</th></tr>"]
    for question in session.questions:
        mean = (sum(r["questions"][question.id]["points"] for r in graded) / len(graded)) if graded else 0.0
        lines.append(f"<tr><td>{esc(question.id)}</td><td class='n'>{format_points(question.points)}</td>"
                     f"<td class='n'>{100 * _success_rate(question.id, graded):.0f}%</td>"
                     f"<td class='n'>{format_points(mean)}</td></tr>")
    lines.append("</table>")
    return _page(f"Session {session.session_id}: summary", "\n".join(lines))


def write_reports(session, results: list[dict], out) -> None:
    """Write ``grades.csv``, ``feedback/<student>.html`` and ``summary.html`` into ``out``."""
    out = Path(out)
    write_atomically(out / "grades.csv", grades_csv(session, results))
    for row in results:
        write_atomically(out / "feedback" / f"{file_key(row['student'])}.html",
                          feedback_html(session, row))
    write_atomically(out / "summary.html", summary_html(session, results))
