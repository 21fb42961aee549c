"""Find the submissions of a folder and read each one into a clean notebook, or say why not.

Layout: a submissions folder holds ``<student>.ipynb`` files, or ``<student>/`` folders with
exactly one notebook each (any name; ``.ipynb_checkpoints`` and hidden files are ignored).
The student id is the file stem or the folder name.

Reading (:func:`read_submission`) never raises for a bad file: it returns an
:class:`Intake` whose ``error`` says in plain words what is wrong, and the batch records an
``invalid`` row and goes on. Checked, in order: the file can be read; it is at most
``max_bytes``; it is UTF-8 (a byte-order mark is tolerated); it is JSON; it looks like a
notebook (``nbformat`` 3 is upgraded to 4; 1, 2 and unknown majors are refused); it has a
list of cells that are objects with a string ``cell_type`` and a text ``source``. Symbolic
links are refused (a link could point at the solutions).

Another session's notebook: when ``metadata.course.session`` names a different session,
the notebook is refused (``invalid``), since grading it against the wrong answers would only
produce a confusing zero. A notebook without that metadata (a fresh notebook, or one whose
metadata an editor dropped) is graded anyway: answers are found by name, so the work of a
student whose tool lost the metadata still counts; the row's message notes it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import re
from pathlib import Path

import nbformat

#: Default size cap of one submission file, in bytes.
MAX_BYTES = 20 * 1024**2
_SAFE = re.compile(r"[A-Za-z0-9._@+-]+")


@dataclasses.dataclass(frozen=True)
class Submission:
    """One entry of a submissions folder.

    Attributes
    ----------
    student : str
        The student id (file stem or folder name).
    path : pathlib.Path or None
        The notebook file; ``None`` when the entry has no usable notebook.
    problem : str
        Why the entry cannot be graded ("" when it can be read).
    """

    student: str
    path: Path | None
    problem: str = ""

    @property
    def key(self) -> str:
        """A file-name-safe version of the student id, unique per id."""
        return file_key(self.student)


@dataclasses.dataclass(frozen=True)
class Intake:
    """The result of reading a submission.

    Attributes
    ----------
    nb : nbformat.NotebookNode or None
        A version-4 notebook with outputs cleared, or ``None`` if unusable.
    error : str
        Why it is unusable ("" when ``nb`` is set).
    note : str
        Something worth telling although the notebook is graded (e.g. no session metadata).
    digest : str
        SHA-256 (hex) of the file's bytes ("" if they could not be read).
    """

    nb: object
    error: str = ""
    note: str = ""
    digest: str = ""


def file_key(student: str) -> str:
    """``student`` itself when file-name safe, else a cleaned name plus a short hash."""
    if _SAFE.fullmatch(student) and not student.startswith("."):
        return student
    cleaned = re.sub(r"[^A-Za-z0-9._@+-]+", "_", student).strip("._")[:60] or "student"
    return f"{cleaned}-{hashlib.sha256(student.encode('utf-8', 'surrogatepass')).hexdigest()[:10]}"


def _notebooks_in(folder: Path) -> list[Path]:
    found = []
    for path in folder.rglob("*.ipynb"):
        parts = path.relative_to(folder).parts
        if not any(part.startswith(".") for part in parts) and not path.is_dir():
            found.append(path)
    return sorted(found)


def find_submissions(folder) -> list[Submission]:
    """List the submissions of ``folder``, sorted by student id.

    Raises
    ------
    ValueError
        If ``folder`` is not a folder.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ValueError(f"submissions folder {folder} does not exist")
    found: dict[str, list[Path]] = {}
    empty: list[str] = []
    for entry in sorted(folder.iterdir()):
        if entry.name.startswith("."):
            continue
        if entry.suffix == ".ipynb" and not entry.is_dir():
            found.setdefault(entry.stem, []).append(entry)
        elif entry.is_symlink() and entry.is_dir():
            empty.append(entry.name)
        elif entry.is_dir():
            notebooks = _notebooks_in(entry)
            if notebooks:
                found.setdefault(entry.name, []).extend(notebooks)
            else:
                empty.append(entry.name)
    result = []
    for student, paths in found.items():
        if len(paths) == 1:
            result.append(Submission(student, paths[0]))
        else:
            names = ", ".join(str(p.relative_to(folder)) for p in paths[:5])
            result.append(Submission(student, None, f"several notebooks for one student ({names}); "
                                                    "keep exactly one"))
    for student in empty:
        if student not in found:
            linked = (folder / student).is_symlink()
            result.append(Submission(student, None, "the folder is a symbolic link" if linked
                                     else "the folder holds no .ipynb notebook"))
    return sorted(result, key=lambda s: s.student)


def _megabytes(size: int) -> str:
    return f"{size / 1024**2:.1f} MB"


def _normalized(data: dict):
    """A clean version-4 notebook from decoded JSON, or raise ValueError saying why not."""
    major = data.get("nbformat")
    if type(major) is not int:
        raise ValueError("not a notebook (no nbformat version)")
    if major not in (3, 4):
        raise ValueError(f"notebook format {major} is not supported (only 3 and 4)")
    nb = nbformat.from_dict(data)
    if major == 3:
        if not isinstance(nb.get("worksheets"), list):
            raise ValueError("not a notebook (nbformat 3 without worksheets)")
        try:
            nb = nbformat.convert(nb, 4)
        except Exception as exc:  # the upgrade code raises assorted exceptions on odd input
            raise ValueError(f"cannot upgrade this nbformat 3 notebook ({type(exc).__name__})") from None
    cells = nb.get("cells")
    if not isinstance(cells, list):
        raise ValueError("not a notebook (no list of cells)")
    clean = nbformat.v4.new_notebook()
    metadata = nb.get("metadata")
    clean.metadata = nbformat.from_dict(metadata if isinstance(metadata, dict) else {})
    for index, cell in enumerate(cells):
        if not isinstance(cell, dict) or not isinstance(cell.get("cell_type"), str):
            raise ValueError(f"cell {index + 1} is not a notebook cell")
        source = cell.get("source", "")
        if isinstance(source, list) and all(isinstance(line, str) for line in source):
            source = "".join(source)
        if not isinstance(source, str):
            raise ValueError(f"cell {index + 1} has no text source")
        meta = cell.get("metadata") if isinstance(cell.get("metadata"), dict) else {}
        kind = cell["cell_type"]
        if kind == "code":
            new = nbformat.v4.new_code_cell(source, metadata=meta)
        elif kind == "markdown":
            new = nbformat.v4.new_markdown_cell(source, metadata=meta)
        else:
            new = nbformat.v4.new_raw_cell(source, metadata=meta)
        if isinstance(cell.get("id"), str):
            new["id"] = cell["id"]
        clean.cells.append(new)
    return clean


def read_submission(path, session, *, max_bytes: int = MAX_BYTES) -> Intake:
    """Read the submission at ``path`` for ``session`` (a :class:`grader.authoring.Session`).

    Returns
    -------
    Intake
        ``nb`` set when it can be graded, otherwise ``error`` says why. Never raises for a
        bad file.
    """
    path = Path(path)
    if path.is_symlink():
        return Intake(None, "the submission is a symbolic link, not a notebook file")
    try:
        size = path.stat().st_size
        if size > max_bytes:
            return Intake(None, f"the file is {_megabytes(size)}, over the {_megabytes(max_bytes)} "
                                "limit (clear the outputs before submitting)")
        raw = path.read_bytes()
    except OSError as exc:
        return Intake(None, f"the file cannot be read ({exc.strerror or type(exc).__name__})")
    digest = hashlib.sha256(raw).hexdigest()
    if len(raw) > max_bytes:
        return Intake(None, f"the file is over the {_megabytes(max_bytes)} limit", digest=digest)
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        return Intake(None, f"the file is not UTF-8 text (bad byte at offset {exc.start})", digest=digest)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        return Intake(None, f"the file is not valid JSON (line {exc.lineno}, column {exc.colno}: "
                            f"{exc.msg})", digest=digest)
    except RecursionError:
        return Intake(None, "the file is not valid JSON (nested too deeply)", digest=digest)
    if not isinstance(data, dict):
        return Intake(None, "not a notebook (the JSON is not an object)", digest=digest)
    try:
        nb = _normalized(data)
    except ValueError as exc:
        return Intake(None, str(exc), digest=digest)
    course = nb.metadata.get("course")
    theirs = course.get("session") if isinstance(course, dict) else None
    if theirs is None:
        return Intake(nb, note="the notebook has no session metadata; graded as "
                               f"{session.session_id} anyway", digest=digest)
    if str(theirs) != session.session_id:
        shown = str(theirs)[:40]
        return Intake(None, f"this is the notebook of session {shown!r}, not of "
                            f"{session.session_id} ({session.name})", digest=digest)
    return Intake(nb, digest=digest)
