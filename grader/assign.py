"""Write the student version of a session source, and check that it is up to date.

The student notebook ``notebooks/<name>.ipynb`` is a pure function of the source
``solutions/<name>.ipynb``:

- every solution block is replaced by its placeholder (``grader.authoring.solution_blocks``);
- hidden cells are removed, and so are all outputs and execution counts;
- right after the title cell comes a *setup cell* (metadata ``grader = {"setup": true}``)
  of a few lines that builds the self-check from the public specs (one compressed line,
  decoded by ``grader.selfcheck.make_checker``), and after each question cell a
  one-line cell ``check("<id>")`` (metadata ``grader = {"check": "<id>"}``);
- cell ids are stable: ``<id>`` for a question cell, ``<id>-check`` for its check cell,
  ``self-check-setup`` for the setup cell, the source's own id for other cells;
- the kernelspec is ``python3`` and the notebook metadata holds nothing else that changes.

The text is serialized by nbformat (sorted keys) with a trailing newline, so that
regenerating gives byte-identical output and ``check`` can compare bytes.
"""

from __future__ import annotations

import argparse
import copy
import json
import re
import sys
from pathlib import Path

import nbformat
from nbformat import v4

from grader import variants
from grader.authoring import (MANUAL_PROMPT, Session, grader_metadata, load_session, mask_magics,
                              solution_blocks)
from grader.report import write_atomically
from grader.selfcheck import encode_specs

SETUP_CELL_ID = "self-check-setup"
KEPT_CELL_METADATA = ("tags", "slideshow", "jupyter", "editable", "deletable")
KERNELSPEC = {"name": "python3", "display_name": "Python 3", "language": "python"}
_CELL_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")

_SETUP_TEMPLATE = '''\
# Self-check: run this cell first. Then check("q1") tells you whether your answer to q1 can be
# graded (its type, shape, range, public examples). It knows only the public checks (the long
# string below, compressed): never the graded answers, so it cannot tell you your grade.
try:
    from grader.selfcheck import make_checker
except ImportError:  # the course kit is not installed: no self-check
    def make_checker(specs, namespace):
        return lambda qid=None: print("check needs the course kit: pip install -e .") or False
check = make_checker("{specs}", globals())'''


def public_specs(session: Session) -> list[dict]:
    """The per-question data the student's self-check receives (nothing secret).

    Returns
    -------
    list of dict
        One ``{"id", "kind", "name", "points", "tolerance", "public"}`` per question.
    """
    return [
        {"id": q.id, "kind": q.kind, "name": q.name, "points": q.points,
         "tolerance": dict(q.tolerance), "public": dict(q.public)}
        for q in session.automatic_questions
    ]


def setup_source(session: Session) -> str:
    """Source of the setup cell that defines ``check`` in the student's notebook.

    The public specs travel as one compressed line (:func:`grader.selfcheck.encode_specs`), so
    the cell stays short enough to read; they hold nothing that the old literal did not.
    """
    return _SETUP_TEMPLATE.format(specs=encode_specs(public_specs(session)))


def student_source(source: str, value_name: str | None = None) -> str:
    """Replace every solution block of a code cell's source by its placeholder.

    Raises
    ------
    ValueError
        If the markers are malformed, or the student version does not parse.
    """
    lines = source.split("\n")
    for block in reversed(solution_blocks(source, value_name)):
        lines[block.begin: block.end + 1] = list(block.placeholder)
    try:
        compile(mask_magics(lines), "<student cell>", "exec")
    except SyntaxError as exc:
        raise ValueError(f"the student version does not parse (line {exc.lineno}: {exc.msg})") from None
    return "\n".join(lines)


def _kept_metadata(cell) -> dict:
    return {k: copy.deepcopy(v) for k, v in cell.get("metadata", {}).items() if k in KEPT_CELL_METADATA}


def _free_id(cell, index: int, used: set) -> str:
    """The source cell's id when valid and free, else ``cell-<index>``; marked as used."""
    cell_id = cell.get("id")
    if not (isinstance(cell_id, str) and _CELL_ID.fullmatch(cell_id) and cell_id not in used):
        cell_id, n = f"cell-{index}", 0
        while cell_id in used:
            n += 1
            cell_id = f"cell-{index}-{n}"
    used.add(cell_id)
    return cell_id


def _manual_cell(cell, question, index: int, metadata: dict):
    """The student's cell of a manual question: a markdown cell asks for the answer (the
    source holds the model answer), a code cell keeps its code outside the solution blocks."""
    metadata["grader"] = {"id": question.id, "kind": question.kind, "points": question.points}
    metadata["deletable"] = False
    if cell.cell_type == "markdown":
        prompt = MANUAL_PROMPT.format(points=f"{question.points:g}")
        return v4.new_markdown_cell(prompt, id=question.id, metadata=metadata)
    try:
        source = student_source(cell.source)
    except ValueError as exc:
        raise ValueError(f"cell {index} (question {question.id}): {exc}") from None
    return v4.new_code_cell(source, id=question.id, metadata=metadata)


def student_notebook(session: Session, code: str | None = None):
    """Build the student notebook of ``session`` (a new ``NotebookNode``; the source is untouched).

    With variants (:mod:`grader.variants`), the variant cell derives the student's parameters
    from their personal code; ``code`` writes that code into it (a personalized notebook).
    """
    questions = {q.id: q for q in session.questions}
    reserved = ({SETUP_CELL_ID, variants.CELL_ID} | set(questions)
                | {f"{qid}-check" for qid in questions})
    used = set(reserved)
    cells = []
    for index, cell in enumerate(session.notebook.cells):
        meta = grader_metadata(cell)
        if "hidden_for" in meta:
            continue
        question = questions.get(meta.get("id")) if meta else None
        metadata = _kept_metadata(cell)
        if variants.is_variant_cell(cell):
            metadata["grader"], metadata["deletable"] = {variants.CELL_KEY: True}, False
            cells.append(v4.new_code_cell(
                variants.student_cell_source(session.session_id, session.variants, code),
                id=variants.CELL_ID, metadata=metadata))
        elif question is not None and not question.automatic:
            cells.append(_manual_cell(cell, question, index, metadata))
        elif cell.cell_type != "code":
            new = copy.deepcopy(cell)
            new["id"], new["metadata"] = _free_id(cell, index, used), metadata
            cells.append(new)
        elif question is None:
            try:
                source = student_source(cell.source)
            except ValueError as exc:
                raise ValueError(f"cell {index}: {exc}") from None
            cells.append(v4.new_code_cell(source, id=_free_id(cell, index, used), metadata=metadata))
        else:
            value_name = question.name if question.kind == "value" else None
            try:
                source = student_source(cell.source, value_name)
            except ValueError as exc:
                raise ValueError(f"cell {index} (question {question.id}): {exc}") from None
            metadata["grader"] = {"id": question.id, "kind": question.kind,
                                  "name": question.name, "points": question.points}
            metadata["deletable"] = False
            cells.append(v4.new_code_cell(source, id=question.id, metadata=metadata))
            cells.append(v4.new_code_cell(f'check("{question.id}")', id=f"{question.id}-check",
                                          metadata={"grader": {"check": question.id}}))
    setup = v4.new_code_cell(setup_source(session), id=SETUP_CELL_ID,
                             metadata={"grader": {"setup": True}, "deletable": False})
    at = 1 if cells and cells[0].cell_type == "markdown" else 0
    cells.insert(at, setup)
    nb = v4.new_notebook(cells=cells, metadata={
        "course": {"session": session.session_id, "name": session.name},
        "kernelspec": dict(KERNELSPEC),
        "language_info": {"name": "python"},
    })
    nb.nbformat, nb.nbformat_minor = 4, 5
    nbformat.validate(nb)
    return nb


def render(session: Session, code: str | None = None) -> str:
    """The exact text of the student notebook (nbformat JSON plus a trailing newline)."""
    text = nbformat.writes(student_notebook(session, code), version=4)
    return text if text.endswith("\n") else text + "\n"


def _same_file(a: Path, b: Path) -> bool:
    return a.resolve() == b.resolve()


def assign(source_path: str | Path, out_path: str | Path) -> Path:
    """Write the student notebook of the source at ``source_path`` to ``out_path``.

    Returns
    -------
    pathlib.Path
        ``out_path``.

    Raises
    ------
    ValueError
        If the source is malformed, or ``out_path`` is the source itself.
    """
    source_path, out_path = Path(source_path), Path(out_path)
    if out_path.exists() and _same_file(source_path, out_path):
        raise ValueError(f"refusing to overwrite the source {source_path} with its student version")
    write_atomically(out_path, render(load_session(source_path)))
    return out_path


def check(source_path: str | Path, out_path: str | Path) -> bool:
    """True when ``out_path`` holds exactly the student notebook generated from ``source_path``."""
    expected = render(load_session(source_path)).encode("utf-8")
    try:
        return Path(out_path).read_bytes() == expected
    except OSError:
        return False


#: The public type of a question, and the answer types (grader.extract) that have it.
_TYPES = {"float": ("float", "int"), "int": ("int",), "bool": ("bool",), "str": ("str",),
          "array": ("array",), "policy": ("array",), "distribution": ("distribution",)}


def check_variants(session: Session, count: int = 3, cache_dir=None) -> list[str]:
    """Run the solution on the default variant and ``count`` others; the problems found.

    Each variant's references must be computed without error (every question answered, the
    solution scoring full marks against itself), each value answer of the type its question
    declares, and the variants must not all give the same answers. An empty list means all
    is well.
    """
    from grader import batch

    if not session.variants:
        return []
    from grader import intake, sandbox

    settings = batch.Settings(60.0, None, sandbox.Limits(), sandbox.resolve_level("auto"),
                              intake.MAX_BYTES)
    samples = [variants.defaults(session.variants)] + [
        variants.variant_of(variants.personal_code("sample variants", f"student {k}"),
                            session.session_id, session.variants) for k in range(count)]
    problems, seen = [], set()
    for values in samples:
        try:
            answers, _ = batch.reference_answers(session, settings, cache_dir, None, values)
        except batch.GradingError as exc:
            problems.append(f"variant {values}: {exc}")
            continue
        for q in session.automatic_questions:
            declared = q.public.get("type")
            got = answers[q.id].get("type")
            if q.kind == "value" and declared in _TYPES and got not in _TYPES[declared]:
                problems.append(f"variant {values}: {q.id} is a {got}, not a {declared}")
        seen.add(json.dumps(answers, sort_keys=True))
    if len(seen) == 1 and len(samples) > 1:
        problems.append(f"the {len(samples)} variants tried all give the same answers: the "
                        "parameters change nothing graded")
    return problems


def personalized(source_path, roster, secret_path, out_dir) -> list[Path]:
    """Write one student notebook per student of ``roster`` into ``out_dir``, each with its
    personal code (``<id>.ipynb``, :func:`grader.intake.file_key` of the id)."""
    from grader.gradebook import read_roster
    from grader.intake import file_key

    session = load_session(source_path)
    if not session.variants:
        raise ValueError(f"{source_path} declares no variants (course.variants): the same "
                         "notebook serves every student")
    secret = variants.read_secret(secret_path)
    written = []
    for student in read_roster(roster):
        code = variants.personal_code(secret, student["id"])
        path = Path(out_dir) / f"{file_key(student['id'])}.ipynb"
        write_atomically(path, render(session, code))
        written.append(path)
    return written


def default_out_path(source_path: str | Path) -> Path:
    """``notebooks/<name>.ipynb`` next to the folder holding the source."""
    source_path = Path(source_path)
    return source_path.parent.parent / "notebooks" / source_path.name


def main_assign(argv: list[str] | None = None) -> int:
    """The ``assign`` command: ``python -m grader assign SOURCE [--check] [--out PATH]``.

    Returns
    -------
    int
        0 on success (or up to date with ``--check``), 1 when ``--check`` finds the student
        notebook out of date, 2 for usage errors or a malformed source.
    """
    parser = argparse.ArgumentParser(
        prog="python -m grader assign",
        description="Write the student notebook of a session source (solutions replaced by "
                    "placeholders, hidden cells removed, outputs cleared).",
    )
    parser.add_argument("source", type=Path, help="the session source, e.g. solutions/bakery.ipynb")
    parser.add_argument("--out", type=Path, default=None,
                        help="where to write (default: notebooks/<name>.ipynb next to solutions/)")
    parser.add_argument("--check", action="store_true",
                        help="write nothing; exit 1 if the student notebook is out of date (and, "
                             "with variants, if the solution fails on a sample of them)")
    parser.add_argument("--variants", type=int, default=3, metavar="N",
                        help="with --check: variants tried besides the default (default 3)")
    parser.add_argument("--students", type=Path, default=None, metavar="ROSTER",
                        help="write one personalized notebook per student of this roster CSV "
                             "into --out (a folder); needs --secret")
    parser.add_argument("--secret", type=Path, default=None, metavar="FILE",
                        help="the course secret (python -m grader variants secret)")
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return 0 if exc.code == 0 else 2
    if args.students is not None:
        if args.secret is None or args.out is None:
            print("error: --students needs --secret FILE and --out FOLDER", file=sys.stderr)
            return 2
        try:
            written = personalized(args.source, args.students, args.secret, args.out)
        except (ValueError, OSError) as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"wrote {len(written)} personalized notebook(s) into {args.out}")
        return 0
    out = args.out if args.out is not None else default_out_path(args.source)
    try:
        if args.check:
            if not check(args.source, out):
                state = "is out of date with" if out.exists() else "is missing for"
                command = f"python -m grader assign {args.source}" + ("" if args.out is None else f" --out {out}")
                print(f"{out} {state} {args.source}: run `{command}`", file=sys.stderr)
                return 1
            problems = check_variants(load_session(args.source), args.variants)
            for problem in problems:
                print(f"variants: {problem}", file=sys.stderr)
            if problems:
                return 1
            print(f"{out} is up to date with {args.source}")
            return 0
        assign(args.source, out)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {out}")
    return 0
