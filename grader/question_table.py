"""The table of a course's questions: points, book items, and which ones only call the kit.

A session should grade the mathematics, not the reading of the kit's API. This module reads
the session sources and tells, for each question, the item of the book it exercises (its
``book`` metadata) and whether its solution is *answered by the kit*: a solution that does no
computation of its own, only calls of the kit's functions, attribute reads and subscripts.

The rule is syntactic, on the code of the question's solution blocks (:func:`answered_by_kit`):
after dropping comments and ``print`` calls, the code may compute only the inputs of the kit's
calls; everything else is calls of the kit (or of the notebook's own helpers), attribute reads,
subscripts and conversions (``float``, ``int``, ``np.asarray`` ...). It flags what it should in
the sessions' history (``float(backward_induction(m).V[0, 0])``,
``stopping_time_law(mdp, threshold_policy(mdp, best_cutoff(12)))``); it does not try to see
through a deliberate disguise, which a reader of the table would.

Command line (``python -m grader questions``)::

    python -m grader questions solutions/*.ipynb                 # print the table
    python -m grader questions solutions/*.ipynb --markdown FILE # write it as a page
    python -m grader questions solutions/*.ipynb --check         # exit 1 if a rule fails

``--check`` fails when a session gives more than :data:`MAX_KIT_SHARE` of its points to
questions answered by the kit, when a question names no book item, or when one of
:data:`REQUIRED_ITEMS` is graded nowhere.
"""

from __future__ import annotations

import argparse
import ast
import re
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

from grader.authoring import (BEGIN_MARKER, END_MARKER, Session, grader_metadata,
                              load_session)

#: The largest share of a session's points that questions answered by the kit may take.
MAX_KIT_SHARE = 0.10
#: The items of Chapter 1 that some session must grade.
REQUIRED_ITEMS = tuple(f"Exercise 1.{k}" for k in range(1, 8)) + ("Remark 1.11(iii)",)
#: Calls that only convert their argument: they do not count as computing.
CONVERSIONS = frozenset({"float", "int", "bool", "str", "list", "tuple", "dict", "np.asarray",
                         "np.array", "np.float64", "np.int64", "numpy.asarray", "numpy.array"})
#: Syntax that computes something.
_COMPUTING = (ast.BinOp, ast.BoolOp, ast.Compare, ast.AugAssign, ast.IfExp, ast.If, ast.For,
              ast.While, ast.ListComp, ast.SetComp, ast.DictComp, ast.GeneratorExp, ast.Lambda,
              ast.FunctionDef, ast.AsyncFunctionDef)
_ITEM = re.compile(r"\b(?:Exercise|Example|Proposition|Remark|Definition|Lemma|Theorem|Section"
                   r"|Chapter|Table|Figure)\s+\d+(?:\.\d+)?(?:\([ivx]+\))?")


@dataclass(frozen=True)
class QuestionRow:
    """One question of the table.

    Attributes
    ----------
    session : str
        The session id (``"H01"``).
    question : str
        The question id.
    kind : str
        ``"value"``, ``"function"`` or ``"manual"``; ``"choice"`` for a value question with
        public ``choices``.
    points : float
        Its points.
    book : str
        The book item(s) it exercises (``""`` when the metadata names none).
    kit_calls : tuple of str
        The kit's functions its solution calls, in order of first use.
    by_kit : bool
        Whether the solution is answered by the kit (:func:`answered_by_kit`).
    """

    session: str
    question: str
    kind: str
    points: float
    book: str
    kit_calls: tuple[str, ...]
    by_kit: bool


def solution_code(source: str) -> str:
    """The code inside the solution blocks of a cell's source, dedented, blocks joined."""
    lines, inside, blocks = source.splitlines(), False, []
    for line in lines:
        stripped = line.strip()
        if stripped == BEGIN_MARKER:
            inside, block = True, []
        elif stripped == END_MARKER:
            inside = False
            blocks.append(textwrap.dedent("\n".join(block)))
        elif inside:
            block.append(line)
    return "\n".join(blocks)


def kit_names(session: Session) -> frozenset[str]:
    """The names a session provides to its questions: the kit and the notebook's own helpers.

    That is every name imported from the kit (``from course... import``, ``import course``)
    in a code cell, and every function or class defined at the top level of a code cell
    that is not a question cell (a helper the notebook gives, such as a model builder).
    """
    names = set()
    for cell in session.notebook.cells:
        if cell.cell_type != "code":
            continue
        try:
            tree = ast.parse(_drop_magics(cell.source))
        except SyntaxError:
            continue
        if not grader_metadata(cell).get("id"):
            names.update(node.name for node in tree.body
                         if isinstance(node, (ast.FunctionDef, ast.ClassDef)))
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "course":
                names.update(alias.asname or alias.name for alias in node.names)
            elif isinstance(node, ast.Import):
                names.update((alias.asname or alias.name).split(".")[0] for alias in node.names
                             if alias.name.split(".")[0] == "course")
    return frozenset(names)


def _drop_magics(source: str) -> str:
    return "\n".join("" if line.lstrip().startswith(("%", "!")) else line
                     for line in source.splitlines())


def _dotted(node) -> str:
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        parts.append(node.id)
        return ".".join(reversed(parts))
    return ""


def _calls(tree) -> list[ast.Call]:
    return [node for node in ast.walk(tree) if isinstance(node, ast.Call)]


def _is_kit_call(node, kit) -> bool:
    return isinstance(node, ast.Call) and _dotted(node.func).split(".")[0] in kit


def _kit_arguments(tree, kit) -> set[int]:
    """The ids of the nodes that lie inside the arguments of a call of the kit."""
    inside = set()
    for call in _calls(tree):
        if _is_kit_call(call, kit):
            for arg in [*call.args, *(k.value for k in call.keywords)]:
                inside.update(id(n) for n in ast.walk(arg))
    return inside


def _computes(node, kit) -> bool:
    """Whether ``node`` itself is a computation (an operator, a loop, a non-kit call ...)."""
    if isinstance(node, ast.UnaryOp):
        return isinstance(node.op, (ast.Not, ast.Invert))    # a sign is not a computation
    if isinstance(node, _COMPUTING):
        return True
    if isinstance(node, ast.Call):
        name = _dotted(node.func)
        if name in CONVERSIONS or name.split(".")[0] in kit:
            return False
        # a method of an object (a law's .cvar, a result's .value) reads the kit's result
        return not (isinstance(node.func, ast.Attribute)
                    and name.split(".")[0] not in ("np", "numpy", "math"))
    return False


def answered_by_kit(code: str, kit: frozenset[str] | set[str] = frozenset()) -> bool:
    """Whether a solution's code does no computation of its own.

    Parameters
    ----------
    code : str
        The solution's code (the inside of its solution blocks).
    kit : set of str
        The names the session provides (:func:`kit_names`); a call of one of them, or of an
        attribute of one (``mc.mean_estimate``), is a call of the kit.

    Returns
    -------
    bool
        True when, ``print`` calls dropped, the code computes nothing but the kit's inputs:
        every computation (an operator other than a sign, a loop, comprehension,
        conditional or definition, a call other than the kit's, a method's or a conversion)
        lies inside the arguments of a call of the kit, or in an assignment whose names are
        only used there (``rush = np.full(...)`` then ``kit_function(model, rush)``). An empty
        solution, or one of constants only (the letter of a choice), is not answered by the kit.

    Raises
    ------
    ValueError
        If the code is not Python.
    """
    try:
        tree = ast.parse(_drop_magics(code))
    except SyntaxError as exc:
        raise ValueError(f"the solution is not Python: {exc.msg} (line {exc.lineno})") from None
    body = [s for s in tree.body if not (isinstance(s, ast.Expr) and isinstance(s.value, ast.Call)
                                         and _dotted(s.value.func) == "print")]
    if not body:
        return False
    module = ast.Module(body=body, type_ignores=[])
    calls = {id(c.func) for c in _calls(module)}
    if not any(isinstance(n, ast.Name) and isinstance(n.ctx, ast.Load) and id(n) not in calls
               or _is_kit_call(n, kit) for n in ast.walk(module)):
        return False                # constants only: a choice, written by the student
    inputs = _kit_arguments(module, kit)
    for statement in body:
        if not any(_computes(n, kit) and id(n) not in inputs for n in ast.walk(statement)):
            continue
        targets = statement.targets if isinstance(statement, ast.Assign) else []
        names = {t.id for t in targets if isinstance(t, ast.Name)}
        if not names or len(names) != len(targets):
            return False
        uses = [n for n in ast.walk(module) if isinstance(n, ast.Name) and n.id in names
                and isinstance(n.ctx, ast.Load)]
        if not uses or any(id(n) not in inputs for n in uses):
            return False            # the computed value is the answer, or is worked on further
    return True


def called_kit_functions(code: str, kit) -> tuple[str, ...]:
    """The kit's functions that ``code`` calls, in order of first appearance."""
    try:
        tree = ast.parse(_drop_magics(code))
    except SyntaxError:
        return ()
    seen = []
    for call in sorted(_calls(tree), key=lambda c: (c.lineno, c.col_offset)):
        name = _dotted(call.func)
        if name and name.split(".")[0] in kit and name not in seen:
            seen.append(name)
    return tuple(seen)


def session_rows(session: Session) -> list[QuestionRow]:
    """The rows of one session's questions, in the notebook's order."""
    kit = kit_names(session)
    cells = {grader_metadata(c).get("id"): c for c in session.notebook.cells
             if grader_metadata(c).get("id")}
    rows = []
    for q in session.questions:
        code = solution_code(cells[q.id].source) if cells[q.id].cell_type == "code" else ""
        manual = q.kind == "manual"
        kind = "choice" if q.kind == "value" and "choices" in q.public else q.kind
        rows.append(QuestionRow(session.session_id, q.id, kind, float(q.points), q.book,
                                () if manual else called_kit_functions(code, kit),
                                False if manual else answered_by_kit(code, kit)))
    return rows


def book_items(text: str) -> set[str]:
    """The book items named in a ``book`` field (``"Exercise 1.4; Proposition 1.15"``)."""
    return set(_ITEM.findall(text))


def problems(rows: list[QuestionRow]) -> list[str]:
    """What breaks the rules: the kit's share per session, missing book items, coverage."""
    found = []
    for session in dict.fromkeys(r.session for r in rows):
        mine = [r for r in rows if r.session == session]
        total = sum(r.points for r in mine)
        by_kit = sum(r.points for r in mine if r.by_kit)
        if by_kit > MAX_KIT_SHARE * total + 1e-9:
            found.append(f"{session}: {by_kit:g} of {total:g} points ({by_kit / total:.0%}) are "
                         f"answered by the kit ({', '.join(r.question for r in mine if r.by_kit)}); "
                         f"at most {MAX_KIT_SHARE:.0%} may be")
        found += [f"{session} {r.question}: no book item (metadata 'book')"
                  for r in mine if not book_items(r.book)]
    graded = set().union(*(book_items(r.book) for r in rows)) if rows else set()
    found += [f"{item} is graded in no session" for item in REQUIRED_ITEMS if item not in graded]
    return found


def markdown(rows: list[QuestionRow]) -> str:
    """The table as a markdown page (the one ``docs/questions.md`` holds)."""
    out = ["# The graded questions", "",
           "Generated by `python -m grader questions solutions/*.ipynb --markdown docs/questions.md`;",
           "a test checks that this page is up to date. *By the kit* marks a question whose",
           "solution only calls the kit (`grader/question_table.py` states the rule); at most",
           f"{MAX_KIT_SHARE:.0%} of a session's points may go to such questions.", ""]
    for session in sorted({r.session for r in rows}):
        mine = [r for r in rows if r.session == session]
        total = sum(r.points for r in mine)
        by_kit = sum(r.points for r in mine if r.by_kit)
        out += [f"## {session}", "",
                f"{len(mine)} questions, {total:g} points; answered by the kit: {by_kit:g} "
                f"points ({by_kit / total:.0%}).", "",
                "| question | kind | points | book | kit functions in the solution | by the kit |",
                "|---|---|---|---|---|---|"]
        out += [f"| {r.question} | {r.kind} | {r.points:g} | {r.book or '—'} | "
                f"{', '.join(f'`{k}`' for k in r.kit_calls) or '—'} | {'yes' if r.by_kit else 'no'} |"
                for r in mine]
        out.append("")
    out += ["## Chapter 1 items and where they are graded", "", "| item | questions |", "|---|---|"]
    for item in REQUIRED_ITEMS:
        where = sorted(f"{r.session} {r.question}" for r in rows if item in book_items(r.book))
        out.append(f"| {item} | {', '.join(where) or '**none**'} |")
    return "\n".join(out) + "\n"


def main_questions(argv: list[str]) -> int:
    """``python -m grader questions SOURCE... [--markdown FILE] [--check]``."""
    parser = argparse.ArgumentParser(prog="python -m grader questions",
                                     description="The table of the sessions' questions.")
    parser.add_argument("sources", nargs="+", type=Path, help="session source notebooks")
    parser.add_argument("--markdown", type=Path, help="write the table as a markdown page")
    parser.add_argument("--check", action="store_true",
                        help="exit with status 1 when a rule of the table fails")
    args = parser.parse_args(argv)
    try:
        rows = [row for source in args.sources for row in session_rows(load_session(source))]
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.markdown:
        args.markdown.write_text(markdown(rows), encoding="utf-8")
    else:
        for r in rows:
            print(f"{r.session} {r.question:<5} {r.kind:<8} {r.points:>4g}  "
                  f"{'BY THE KIT' if r.by_kit else 'own work  '}  {r.book or '(no book item)'}"
                  + (f"  [{', '.join(r.kit_calls)}]" if r.kit_calls else ""))
    found = problems(rows) if args.check else [p for p in problems(rows) if "graded in no" not in p]
    for line in found:
        print(f"{'error' if args.check else 'note'}: {line}", file=sys.stderr)
    return 1 if args.check and found else 0
