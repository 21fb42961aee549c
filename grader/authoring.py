"""Read a session source notebook: its questions, solution blocks and hidden calls.

A session source ``solutions/<name>.ipynb`` is an ordinary notebook with three kinds of
annotations (``docs/authoring.md`` explains them with an example):

- notebook metadata ``course = {"session": "H01", "name": "bakery"}``, with optionally
  ``"late"``: the due date and late policy (:mod:`grader.late`), and ``"variants"``: the
  parameters drawn per student (:mod:`grader.variants`), with their one variant cell;
- *question cells*: code cells whose metadata ``grader`` holds ``id``, ``kind``
  (``"value"`` or ``"function"``), ``name``, ``points`` and optionally ``tolerance`` and
  ``public``; or markdown or code cells of kind ``"manual"`` (graded by hand from a review
  sheet, :mod:`grader.review`), whose metadata holds ``id``, ``kind``, ``points`` and
  ``rubric``;
- *hidden cells*: code cells whose metadata ``grader`` is ``{"hidden_for": "<id>"}``; their
  source ends with an expression giving the hidden calls of a function question.

Solutions are delimited inside code cells by the lines ``### BEGIN SOLUTION`` and
``### END SOLUTION``. This module only reads and validates; ``grader.assign`` writes the
student version. Every malformed annotation raises a ``ValueError`` naming the cell.
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import json
import keyword
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

BEGIN_MARKER = "### BEGIN SOLUTION"
END_MARKER = "### END SOLUTION"
PLACEHOLDER_PREFIX = "# PLACEHOLDER:"
FUNCTION_PLACEHOLDER = 'raise NotImplementedError("replace this line with your code")'

KINDS = ("value", "function", "manual")
#: The kinds graded by the grader itself (a manual question is scored by hand).
AUTOMATIC_KINDS = ("value", "function")
PUBLIC_TYPES = ("float", "int", "array", "distribution", "policy", "str", "bool")
PUBLIC_KEYS = ("type", "shape", "range", "cases", "choices")
QUESTION_KEYS = ("id", "kind", "name", "points", "tolerance", "public", "book")
MANUAL_KEYS = ("id", "kind", "points", "rubric", "book")
#: What the student finds in a manual question's markdown cell (the source holds the model answer).
MANUAL_PROMPT = "*Your answer here (graded by hand, {points} points).*"
DEFAULT_TOLERANCE = {"rtol": 1e-6, "atol": 1e-9}
RESERVED_NAMES = frozenset({"check"})

_QUESTION_ID = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,31}")
_SESSION_WORD = re.compile(r"[A-Za-z0-9_-]{1,64}")


@dataclass(frozen=True)
class Question:
    """One graded question of a session.

    Attributes
    ----------
    id : str
        Question id, e.g. ``"q1"``; unique in the session.
    kind : str
        ``"value"`` (a named result of the notebook), ``"function"`` (a function the
        grader calls on hidden inputs) or ``"manual"`` (a cell read and scored by hand).
    name : str
        The variable or function name looked up in the notebook's namespace (``""`` for a
        manual question).
    points : int or float
        Points of the question (positive).
    tolerance : dict
        ``{"rtol": float, "atol": float}``, defaults filled in from ``DEFAULT_TOLERANCE``.
    public : dict
        What the student's self-check may use: ``type``, ``shape``, ``range``, ``cases``.
    hidden_calls : str or None
        Source of the hidden cell of a function question (statements ending with an
        expression that evaluates to the list of calls); ``None`` for a value question.
    rubric : str or None
        How a manual question is scored (shown on the review sheet and the feedback page);
        ``None`` for the other kinds.
    book : str
        The item of the book the question exercises, e.g. ``"Exercise 1.2"`` (``""`` when
        not given); listed in the question table (:mod:`grader.question_table`).
    """

    id: str
    kind: str
    name: str
    points: int | float
    tolerance: dict
    public: dict
    hidden_calls: str | None
    rubric: str | None = None
    book: str = ""

    @property
    def automatic(self) -> bool:
        """Whether the grader scores this question itself (every kind but ``"manual"``)."""
        return self.kind in AUTOMATIC_KINDS


@dataclass(frozen=True)
class Session:
    """A parsed session source.

    Attributes
    ----------
    session_id : str
        Session id, e.g. ``"H01"``.
    name : str
        Notebook name, e.g. ``"bakery"`` (the student file is ``notebooks/<name>.ipynb``).
    questions : tuple of Question
        In notebook order.
    source_hash : str
        SHA-256 (hex) of the canonical serialization of the source notebook.
    notebook : nbformat.NotebookNode
        The source notebook itself (treat as read-only; copy before changing it).
    path : pathlib.Path or None
        Where the source was read from, when it came from a file.
    late : dict or None
        The due date and late policy of the metadata ``course.late`` (checked by
        :func:`grader.late.make_policy`), None when the session states none.
    variants : dict or None
        The variant parameters of the metadata ``course.variants`` (checked by
        :func:`grader.variants.check_spec`), None when every student has the same numbers.
    """

    session_id: str
    name: str
    questions: tuple[Question, ...]
    source_hash: str
    notebook: Any = field(compare=False, repr=False)
    path: Path | None = field(default=None, compare=False)
    late: dict | None = field(default=None, compare=False)
    variants: dict | None = field(default=None, compare=False)

    @property
    def ids(self) -> tuple[str, ...]:
        """Question ids in notebook order."""
        return tuple(q.id for q in self.questions)

    @property
    def automatic_questions(self) -> tuple[Question, ...]:
        """The questions the grader scores itself, in notebook order."""
        return tuple(q for q in self.questions if q.automatic)

    @property
    def manual_questions(self) -> tuple[Question, ...]:
        """The questions scored by hand, in notebook order."""
        return tuple(q for q in self.questions if not q.automatic)

    @property
    def max_points(self) -> float:
        """Sum of the points of all questions."""
        return sum(q.points for q in self.questions)

    def question(self, qid: str) -> Question:
        """Return the question with id ``qid`` (``KeyError`` if there is none)."""
        for q in self.questions:
            if q.id == qid:
                return q
        raise KeyError(f"session {self.session_id} has no question {qid!r}")


@dataclass(frozen=True)
class SolutionBlock:
    """A ``### BEGIN SOLUTION`` ... ``### END SOLUTION`` block of a cell's source.

    Attributes
    ----------
    begin, end : int
        0-based line indices of the two marker lines (inclusive).
    placeholder : tuple of str
        The lines that replace the block in the student version.
    """

    begin: int
    end: int
    placeholder: tuple[str, ...]


def grader_metadata(cell) -> dict:
    """Return the cell's ``grader`` metadata (``{}`` when absent)."""
    meta = cell.get("metadata", {}).get("grader")
    return {} if meta is None else meta


def final_expression_program(source: str, target: str) -> str:
    """Rewrite ``source`` so that the value of its final expression is stored in ``target``.

    Hidden cells and public ``cases`` are small programs: any statements, then one
    expression. The result is plain Python code (comments are dropped).

    Raises
    ------
    ValueError
        If the source does not parse or does not end with an expression.
    """
    try:
        tree = ast.parse(source)
    except SyntaxError as exc:
        raise ValueError(f"does not parse as Python (line {exc.lineno}: {exc.msg})") from None
    if not tree.body or not isinstance(tree.body[-1], ast.Expr):
        raise ValueError("must end with an expression (the list of calls or cases)")
    last = tree.body[-1]
    assign = ast.Assign(targets=[ast.Name(id=target, ctx=ast.Store())], value=last.value)
    tree.body[-1] = ast.copy_location(assign, last)
    return ast.unparse(ast.fix_missing_locations(tree))


def mask_magics(lines: list[str]) -> str:
    """Join ``lines``, with IPython magics and shell escapes replaced by ``pass`` (same line count)."""
    out = []
    for line in lines:
        stripped = line.lstrip()
        if stripped.startswith(("%", "!")):
            out.append(line[: len(line) - len(stripped)] + "pass")
        else:
            out.append(line)
    return "\n".join(out)


def _function_body_lines(lines: list[str]) -> set[int]:
    """1-based line numbers lying inside the body of some ``def`` of the source."""
    try:
        tree = ast.parse(mask_magics(lines))
    except SyntaxError as exc:
        raise ValueError(f"does not parse as Python (line {exc.lineno}: {exc.msg})") from None
    inside = set()
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            inside.update(range(node.lineno + 1, node.end_lineno + 1))
    return inside


def solution_blocks(source: str, value_name: str | None = None) -> list[SolutionBlock]:
    """Find the solution blocks of a code cell's source and their placeholders.

    Parameters
    ----------
    source : str
        The cell's source.
    value_name : str, optional
        The question's name when the cell is a value question's cell: a top-level block
        there defaults to ``<value_name> = None  # your answer``.

    Returns
    -------
    list of SolutionBlock
        In source order.

    Raises
    ------
    ValueError
        For unbalanced or nested markers, a malformed marker line, or a block whose
        placeholder cannot be chosen (a block outside any function, other than a top-level
        block of a value question, needs an explicit ``# PLACEHOLDER: <code>`` line).
    """
    lines = source.split("\n")
    spans, opened = [], None
    for i, line in enumerate(lines):
        text = line.strip()
        if text == BEGIN_MARKER:
            if opened is not None:
                raise ValueError(f"line {i + 1}: BEGIN SOLUTION inside another solution block")
            opened = i
        elif text == END_MARKER:
            if opened is None:
                raise ValueError(f"line {i + 1}: END SOLUTION without a BEGIN SOLUTION")
            spans.append((opened, i))
            opened = None
        elif "BEGIN SOLUTION" in text.upper() or "END SOLUTION" in text.upper():
            raise ValueError(
                f"line {i + 1}: malformed marker {text!r} (write exactly "
                f"{BEGIN_MARKER!r} or {END_MARKER!r} on a line of its own)"
            )
    if opened is not None:
        raise ValueError(f"line {opened + 1}: BEGIN SOLUTION is never closed by END SOLUTION")
    if not spans:
        return []
    in_function = _function_body_lines(lines)
    return [_block(lines, begin, end, in_function, value_name) for begin, end in spans]


def _block(lines, begin, end, in_function, value_name) -> SolutionBlock:
    explicit, first_code = [], None
    for i in range(begin + 1, end):
        line = lines[i]
        text = line.strip()
        if text.startswith(PLACEHOLDER_PREFIX):
            code = text[len(PLACEHOLDER_PREFIX):].strip()
            if not code:
                raise ValueError(f"line {i + 1}: empty PLACEHOLDER line")
            explicit.append(line[: len(line) - len(line.lstrip())] + code)
        elif text and not text.startswith("#") and first_code is None:
            first_code = i
    if explicit:
        return SolutionBlock(begin, end, tuple(explicit))
    anchor = begin if first_code is None else first_code
    indent = lines[anchor][: len(lines[anchor]) - len(lines[anchor].lstrip())]
    if anchor + 1 in in_function:
        return SolutionBlock(begin, end, (indent + FUNCTION_PLACEHOLDER,))
    if indent == "" and value_name is not None:
        return SolutionBlock(begin, end, (f"{value_name} = None  # your answer",))
    raise ValueError(
        f"line {begin + 1}: this solution block needs a '{PLACEHOLDER_PREFIX} <code>' line "
        "(the default placeholder exists only inside a function body, or at top level "
        "in a value question's cell)"
    )


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _check_public(public, kind: str) -> dict:
    if public is None:
        return {}
    if not isinstance(public, dict):
        raise ValueError("'public' must be a dict")
    unknown = sorted(set(public) - set(PUBLIC_KEYS))
    if unknown:
        raise ValueError(f"unknown 'public' keys {unknown} (allowed: {list(PUBLIC_KEYS)})")
    if "type" in public and public["type"] not in PUBLIC_TYPES:
        raise ValueError(f"unknown public type {public['type']!r} (allowed: {list(PUBLIC_TYPES)})")
    shape = public.get("shape")
    if shape is not None and not (
        isinstance(shape, list)
        and all(d is None or (isinstance(d, int) and not isinstance(d, bool) and d >= 0) for d in shape)
    ):
        raise ValueError("public 'shape' must be a list of non-negative ints or nulls")
    bounds = public.get("range")
    if bounds is not None:
        if not (isinstance(bounds, list) and len(bounds) == 2
                and all(b is None or _is_number(b) for b in bounds)):
            raise ValueError("public 'range' must be [low, high] with numbers or nulls")
        if None not in bounds and bounds[0] > bounds[1]:
            raise ValueError("public 'range' has low > high")
    if "choices" in public:
        choices = public["choices"]
        if kind != "value":
            raise ValueError("public 'choices' only make sense for a value question")
        if not (isinstance(choices, list) and len(choices) >= 2
                and all(isinstance(c, (str, int, bool)) for c in choices)
                and len({json.dumps(c) for c in choices}) == len(choices)):
            raise ValueError("public 'choices' must be a list of at least two distinct "
                             "strings, ints or booleans")
    if "cases" in public:
        if kind != "function":
            raise ValueError("public 'cases' only make sense for a function question")
        if not isinstance(public["cases"], str):
            raise ValueError("public 'cases' must be a Python source string")
        try:
            final_expression_program(public["cases"], "_cases")
        except ValueError as exc:
            raise ValueError(f"public 'cases' {exc}") from None
    return dict(public)


def _check_tolerance(tolerance) -> dict:
    if tolerance is None:
        return dict(DEFAULT_TOLERANCE)
    if not isinstance(tolerance, dict):
        raise ValueError("'tolerance' must be a dict with keys rtol and/or atol")
    unknown = sorted(set(tolerance) - set(DEFAULT_TOLERANCE))
    if unknown:
        raise ValueError(f"unknown tolerance keys {unknown} (allowed: rtol, atol)")
    for key, value in tolerance.items():
        if not (_is_number(value) and value >= 0):
            raise ValueError(f"tolerance {key} must be a finite number >= 0, got {value!r}")
    return {**DEFAULT_TOLERANCE, **{k: float(v) for k, v in tolerance.items()}}


def _manual_question(meta: dict) -> Question:
    qid = meta.get("id")
    unknown = sorted(set(meta) - set(MANUAL_KEYS))
    if unknown:
        raise ValueError(f"question {qid}: unknown keys {unknown} for a manual question "
                         f"(allowed: {list(MANUAL_KEYS)})")
    points = meta.get("points")
    if not (_is_number(points) and points > 0):
        raise ValueError(f"question {qid}: 'points' must be a positive number, got {points!r}")
    rubric = meta.get("rubric")
    if not isinstance(rubric, str) or not rubric.strip():
        raise ValueError(f"question {qid}: a manual question needs a 'rubric' (how it is scored)")
    return Question(qid, "manual", "", points, {}, {}, None, rubric, _check_book(meta.get("book"), qid))


def _question(meta: dict) -> Question:
    qid = meta.get("id")
    if not isinstance(qid, str) or not _QUESTION_ID.fullmatch(qid):
        raise ValueError(f"question id {qid!r} must be a short identifier such as 'q1'")
    if meta.get("kind") == "manual":
        return _manual_question(meta)
    unknown = sorted(set(meta) - set(QUESTION_KEYS))
    if unknown:
        raise ValueError(f"unknown grader metadata keys {unknown} (allowed: {list(QUESTION_KEYS)})")
    kind = meta.get("kind")
    if kind not in KINDS:
        raise ValueError(f"question {qid}: unknown kind {kind!r} (allowed: {', '.join(KINDS)})")
    name = meta.get("name")
    if name is None:
        raise ValueError(f"question {qid}: missing 'name' (the variable or function to grade)")
    if not isinstance(name, str) or not name.isidentifier() or keyword.iskeyword(name):
        raise ValueError(f"question {qid}: name {name!r} is not a Python identifier")
    if name in RESERVED_NAMES:
        raise ValueError(f"question {qid}: name {name!r} is reserved by the self-check")
    points = meta.get("points")
    if not (_is_number(points) and points > 0):
        raise ValueError(f"question {qid}: 'points' must be a positive number, got {points!r}")
    try:
        tolerance = _check_tolerance(meta.get("tolerance"))
        public = _check_public(meta.get("public"), kind)
    except ValueError as exc:
        raise ValueError(f"question {qid}: {exc}") from None
    return Question(qid, kind, name, points, tolerance, public, None,
                    book=_check_book(meta.get("book"), qid))


def _check_book(book, qid) -> str:
    if book is None:
        return ""
    if not isinstance(book, str) or not book.strip() or len(book) > 120:
        raise ValueError(f"question {qid}: 'book' must name an item of the book, "
                         f"such as \"Exercise 1.2\" (a short string), got {book!r}")
    return book.strip()


def _where(index: int, cell) -> str:
    cell_id = cell.get("id")
    return f"cell {index}" + (f" (id {cell_id!r})" if cell_id else "")


def parse_session(nb, *, path: str | Path | None = None) -> Session:
    """Parse and validate a session source notebook.

    Parameters
    ----------
    nb : nbformat.NotebookNode
        A version-4 notebook.
    path : str or Path, optional
        Recorded in the result (and used in error messages).

    Returns
    -------
    Session

    Raises
    ------
    ValueError
        Missing session metadata, malformed question metadata, duplicate question ids or
        names, unknown kinds, a hidden cell for an unknown or value question, a function
        question without hidden cell, unbalanced solution markers, no questions at all.
    """
    origin = f"{path}: " if path is not None else ""
    try:
        return _parse(nb, path)
    except ValueError as exc:
        raise ValueError(f"{origin}{exc}") from None


def _parse(nb, path) -> Session:
    course = nb.get("metadata", {}).get("course")
    if not isinstance(course, dict):
        raise ValueError('notebook metadata must hold course = {"session": ..., "name": ...}')
    session_id, name = course.get("session"), course.get("name")
    for key, value in (("session", session_id), ("name", name)):
        if not isinstance(value, str) or not _SESSION_WORD.fullmatch(value):
            raise ValueError(f"notebook metadata course.{key} must be a short word, got {value!r}")
    late = course.get("late")
    if late is not None:
        from grader.late import make_policy

        if not isinstance(late, dict):
            raise ValueError("notebook metadata course.late must be a dict (see grader.late)")
        make_policy(late)
    variants = course.get("variants")
    if variants is not None:
        from grader.variants import check_spec

        check_spec(variants)
    variant_cells = []
    questions, hidden = {}, {}
    for index, cell in enumerate(nb.cells):
        meta = grader_metadata(cell)
        where = _where(index, cell)
        if not isinstance(meta, dict):
            raise ValueError(f"{where}: grader metadata must be a dict")
        if "setup" in meta or "check" in meta:
            raise ValueError(f"{where}: a generated self-check cell; is this a student notebook?")
        if "variant" in meta:
            if meta != {"variant": True} or cell.cell_type != "code":
                raise ValueError(f"{where}: the variant cell is a code cell whose grader metadata "
                                 "is exactly {'variant': true}")
            variant_cells.append(where)
            continue
        question = None
        if cell.cell_type != "code":
            if BEGIN_MARKER in cell.source or END_MARKER in cell.source:
                raise ValueError(f"{where}: solution markers are only supported in code cells")
            if not meta:
                continue
            if cell.cell_type != "markdown" or meta.get("kind") != "manual":
                raise ValueError(f"{where}: grader metadata on a {cell.cell_type} cell (only a "
                                 "manual question may be a markdown cell)")
            try:
                question = _question(meta)
            except ValueError as exc:
                raise ValueError(f"{where}: {exc}") from None
        if "hidden_for" in meta:
            if set(meta) != {"hidden_for"}:
                raise ValueError(f"{where}: a hidden cell's metadata is only {{'hidden_for': id}}")
            qid = meta["hidden_for"]
            if qid in hidden:
                raise ValueError(f"{where}: a second hidden cell for question {qid!r}")
            try:
                final_expression_program(cell.source, "_calls")
            except ValueError as exc:
                raise ValueError(f"{where}: hidden cell for {qid!r} {exc}") from None
            hidden[qid] = (where, cell.source)
            continue
        try:
            if meta and question is None and cell.cell_type == "code":
                question = _question(meta)
            value_name = question.name if question is not None and question.kind == "value" else None
            if cell.cell_type == "code":
                solution_blocks(cell.source, value_name)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
        if question is None:
            continue
        if question.id in questions:
            raise ValueError(f"{where}: duplicate question id {question.id!r}")
        for other in questions.values():
            if question.name and other.name == question.name:
                raise ValueError(f"{where}: questions {other.id} and {question.id} both grade {question.name!r}")
        questions[question.id] = question
    if variants is not None and len(variant_cells) != 1:
        raise ValueError(f"course.variants needs exactly one variant cell (grader metadata "
                         f"{{'variant': true}}), found {len(variant_cells)}")
    if variants is None and variant_cells:
        raise ValueError(f"{variant_cells[0]}: a variant cell, but no course.variants")
    if not questions:
        raise ValueError("no question cells (code cells with grader metadata id/kind/name/points)")
    for qid, (where, _) in hidden.items():
        if qid not in questions:
            raise ValueError(f"{where}: hidden cell for unknown question {qid!r}")
        if questions[qid].kind != "function":
            raise ValueError(f"{where}: hidden cell for {qid!r}, which is a value question")
    final = []
    for q in questions.values():
        if q.kind == "function":
            if q.id not in hidden:
                raise ValueError(f"function question {q.id} has no hidden cell "
                                 f"(a code cell with grader metadata {{'hidden_for': '{q.id}'}})")
            q = dataclasses.replace(q, hidden_calls=hidden[q.id][1])
        final.append(q)
    import nbformat  # imported late: slow to import, and the self-check never needs it

    digest = hashlib.sha256(nbformat.writes(nb).encode("utf-8")).hexdigest()
    return Session(session_id, name, tuple(final), digest, nb, None if path is None else Path(path),
                   None if late is None else dict(late), None if variants is None else dict(variants))


def load_session(path: str | Path) -> Session:
    """Read and parse the session source at ``path`` (``ValueError`` if it is not one)."""
    import nbformat

    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not UTF-8 text") from None
    try:
        nb = nbformat.reads(text, as_version=4)
    except Exception as exc:  # nbformat raises several unrelated exception types
        raise ValueError(f"{path}: not a readable notebook ({exc.__class__.__name__})") from None
    return parse_session(nb, path=path)


def find_session(key: str | Path, solutions_dir: str | Path) -> Session:
    """Find a session source by id, notebook name or path.

    Parameters
    ----------
    key : str or Path
        A session id such as ``"H01"`` (case-insensitive), a notebook name such as
        ``"bakery"``, or the path of a source notebook.
    solutions_dir : str or Path
        The folder holding ``<name>.ipynb`` sources.

    Raises
    ------
    ValueError
        If nothing matches (the message lists the sessions found), or if two sources match.
    """
    key_path = Path(key)
    if key_path.suffix == ".ipynb" or key_path.is_file():
        return load_session(key_path)
    folder = Path(solutions_dir)
    if not folder.is_dir():
        raise ValueError(f"solutions folder {folder} does not exist")
    by_name = folder / f"{key}.ipynb"
    if by_name.is_file():
        return load_session(by_name)
    found, broken = [], []
    for candidate in sorted(folder.glob("*.ipynb")):
        try:
            found.append(load_session(candidate))
        except ValueError:
            broken.append(candidate.name)
    matches = [s for s in found if s.session_id.lower() == str(key).lower() or s.name == str(key)]
    if len(matches) == 1:
        return matches[0]
    if matches:
        names = ", ".join(str(s.path) for s in matches)
        raise ValueError(f"session {key!r} is ambiguous: {names}")
    known = ", ".join(f"{s.session_id} ({s.name})" for s in found) or "none"
    extra = f"; unreadable sources: {', '.join(broken)}" if broken else ""
    raise ValueError(f"no session {key!r} in {folder} (sessions: {known}{extra})")
