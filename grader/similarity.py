"""Who copied from whom: a similarity report across the submissions of one session.

Method
------
Each code cell of each submission is reduced to a sequence of *normalized tokens* by a
small lexer of Python (:func:`normalized_tokens`):

- comments, blank lines, line continuations and the spacing inside a line are dropped, and
  so is every statement made of string literals only (a docstring); indentation only
  counts as "block opens" and "block closes" (so 2 or 4 spaces, tabs, or one statement per
  line or several separated by ``;`` give the same tokens), and a line break inside
  brackets does not count;
- every number is ``N`` and every string (f-strings included) is ``S``: changing a
  literal changes nothing;
- keywords, operators and attribute names (the ``arange`` of ``np.arange``: library API a
  student does not choose) are kept as they are;
- every other name (variables, functions, parameters, modules, builtins) is *abstracted by
  its previous occurrence*: inside each k-gram, a name is written ``V0`` where it occurs
  first and ``Vd`` where the same name occurred ``d`` tokens before (Baker's
  parameterized matching). Renaming consistently (``x`` to ``value`` everywhere) gives
  exactly the same k-grams, while the data flow (which name is used where) still tells
  apart code that only looks alike: ``a = a + b`` and ``a = b + c`` differ.

The k-grams (``k`` consecutive tokens, never across two cells) are hashed to 64 bits and
*winnowed* (Schleimer, Wilkerson and Aiken, 2003): of every ``window`` consecutive
k-grams of a cell, the smallest hash is kept (the rightmost one on ties), so that any
common run of at least ``k + window - 1`` tokens shares at least one fingerprint, while
only about ``2 / (window + 1)`` of the k-grams are stored. A cell shorter than that keeps
all of its k-grams; a cell of fewer than ``k`` tokens has no fingerprint (nothing so short
is evidence of copying).

What does not count
-------------------
The fingerprints of the *template* are removed from every submission before comparing:
the code cells of the session's source notebook (the instructor's solution and the given
code), of the student notebook :mod:`grader.assign` makes from it (the starter code, the
setup and check cells), and of each solution block alone. So two students who kept the
starter code share nothing, and **a student who pasted the instructor's solution is not
paired with another who did the same**: their common code is the solution, which is not
evidence that one copied from the other (whether a student's code resembles the
solution is a question for the grader, not for this report). A fingerprint found in more
than ``common`` submissions (a count, or a fraction of the submissions when below 1) is an
idiom of the class, not evidence, and is removed as well (as MOSS does).

Score
-----
Each submission is the set of its fingerprints (the union over its code cells), so moving
cells around, splitting or merging them changes nothing or almost nothing. A fingerprint
held by ``d`` submissions weighs ``1 / max(d - 1, 1)``: one that only two submissions share
counts fully, one that six students found (a common one-liner) is evidence spread over
the others each could have copied from. With ``W(X)`` the total weight of a set and
``A``, ``B`` the sets of two submissions (``A`` the one with the smaller weight), the pair
scores ``W(A & B) / W(A) * min(1, |A| / min_size)``, in [0, 1]: the share of the smaller
one found in the other (copying a part of someone's work scores high; a verbatim copy
scores 1), damped for a submission of fewer than ``min_size`` fingerprints, which wrote
too little to tell. The shared counts and weights of all pairs come from an inverted index
(fingerprint to the submissions holding it), built and counted with numpy: no pair of
submissions is compared directly, and pairs sharing nothing cost nothing. The matched
cells of a reported pair are found and scored the same way, cell against cell.

Cost: the lexer is one regular expression and a loop (about four times faster than the
standard ``tokenize`` module alone, and it never fails: code that does not parse is lexed
all the same, an unclosed bracket ending at the next line that starts with ``def``,
``return`` and the like), identical cells are lexed once, and everything after lexing is
vectorized. Measured on a 2-core machine shared with other jobs (load about 12): 300
submissions of 50 code cells (900,000 tokens) take about 4.5 s of CPU time, three
quarters of it lexing (the test prints the time).

Everything a student controls (student ids, code) is cleaned with
:func:`grader.text.clean_text` (line by line for code) and HTML-escaped in the report,
which holds no script at all and forbids any with its content security policy.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import html
import keyword
import re
import sys
from collections.abc import Mapping
from pathlib import Path

import numpy as np

from grader.text import clean_text

#: Tokens per k-gram.
DEFAULT_K = 10
#: Winnowing window (k-grams); 1 keeps every k-gram.
DEFAULT_WINDOW = 4
#: Default smallest fingerprint count a score is divided by.
DEFAULT_MIN_SIZE = 20
#: Default limit of submissions a fingerprint may be found in (below 1: a fraction) and count.
DEFAULT_COMMON = 0.2
#: A fingerprint found in at most this many submissions always counts.
MIN_COMMON = 10
#: Longest cell source shown in the report (characters).
MAX_SHOWN = 20_000
#: Most matched cell pairs shown per pair of submissions.
MAX_CELL_PAIRS = 20

_KEYWORDS = frozenset(keyword.kwlist)
_LEXER = re.compile(r"""[ \t\f]*(?:
  (\r\n|\r|\n)
| (\#[^\r\n]*)
| (\\(?:\r\n|\r|\n))
| ((?:[rRbBuUfF]{1,2})?(?:
      '''(?:[^\\]|\\.)*?(?:'''|\Z)
    | \"\"\"(?:[^\\]|\\.)*?(?:\"\"\"|\Z)
    | '(?:[^'\\\r\n]|\\(?:\r\n|.))*(?:'|(?=[\r\n])|\Z)
    | "(?:[^"\\\r\n]|\\(?:\r\n|.))*(?:"|(?=[\r\n])|\Z)))
| (0[xX][0-9a-fA-F_]+|0[bB][01_]+|0[oO][0-7_]+
    |(?:\d[\d_]*(?:\.[\d_]*)?|\.\d[\d_]*)(?:[eE][+-]?\d[\d_]*)?[jJ]?)
| ([^\W\d]\w*)
| (\*\*=|//=|>>=|<<=|\.\.\.|->|:=|[-+*/%&|^@<>=!]=|\*\*|//|<<|>>|[-+*/%&|^~@<>=()\[\]{},:;.!?$`])
| (\S))
""", re.VERBOSE | re.DOTALL)
# group numbers of the lexer (``match.lastindex``)
_NL, _COMMENT, _CONT, _STR, _NUM, _NAME = range(1, 7)
_OPEN, _CLOSE = frozenset("([{"), frozenset(")]}")
# keywords that never occur inside brackets: a line starting with one ends an unclosed bracket
_STATEMENT_KEYWORDS = frozenset({"def", "class", "return", "import", "while", "try", "except",
                                 "finally", "with", "raise", "pass", "break", "continue", "global",
                                 "nonlocal", "assert", "del", "elif"})
# The normalized tokens that are not the text of a lexeme.
_NEWLINE, _INDENT, _DEDENT, _NUMBER, _STRING = "⏎", "⇥", "⇤", "N", "S"
_IDENTIFIER = ""  # placeholder text of a name: its code is set by its previous occurrence
_SPLITMIX = (np.uint64(0xBF58476D1CE4E5B9), np.uint64(0x94D049BB133111EB))
_MULTIPLIER = np.uint64(0x9E3779B97F4A7C15)


# --------------------------------------------------------------------------- tokens

def normalized_tokens(source: str) -> tuple[list[str], list[int]]:
    """The normalized token sequence of one cell's source (see the module docstring).

    Parameters
    ----------
    source : str
        Python code, valid or not; IPython magics (``%time``, ``!ls``) are lexed as code.

    Returns
    -------
    tokens : list of str
        One text per token: a keyword, an operator, an attribute name, ``N`` (a number),
        ``S`` (a string), ``⏎`` (end of a statement), ``⇥`` / ``⇤`` (a block opens /
        closes), or ``""`` for an abstracted name.
    previous : list of int
        For each token, ``-1`` when it is not an abstracted name, else the distance (in
        tokens) to the previous occurrence of the same name in the cell, ``0`` for its
        first occurrence.

    Notes
    -----
    Never raises: an unterminated string runs to the end of its line (or of the cell for a
    triple-quoted one), an unknown character is a token of its own, unbalanced brackets or
    indentation are tolerated.
    """
    tokens: list[str] = []
    previous: list[int] = []
    token, back = tokens.append, previous.append
    last: dict[str, int] = {}
    indents = [0]
    depth = 0
    line_start = 0          # index in ``source`` where the current physical line starts
    at_start = True         # no token yet on the current logical line
    statement = 0           # index in ``tokens`` where the current statement starts
    for match in _LEXER.finditer(source):
        kind = match.lastindex
        if kind <= _CONT:  # a line break, a comment or a line continuation
            if kind != _COMMENT:
                line_start = match.end()
                if kind == _NL and depth == 0 and not at_start:
                    statement = _end_statement(tokens, previous, statement)
                    at_start = True
            continue
        text = match.group(kind)  # without the spacing before it
        begin = match.start(kind)
        if depth and kind == _NAME and text in _STATEMENT_KEYWORDS \
                and not source[line_start:begin].strip():
            depth = 0  # an unclosed bracket: this line starts a new statement (as a reader sees it)
            statement = _end_statement(tokens, previous, statement)
            at_start = True
        if at_start:
            at_start = False
            if depth == 0:
                width = len(source[line_start:begin].expandtabs(8))
                if width > indents[-1]:
                    indents.append(width)
                    token(_INDENT)
                    back(-1)
                else:
                    while width < indents[-1]:
                        indents.pop()
                        token(_DEDENT)
                        back(-1)
                    if width > indents[-1]:  # dedent to a column never used: tolerated
                        indents.append(width)
                statement = len(tokens)
        if kind == _NAME:
            if text in _KEYWORDS or (tokens and tokens[-1] == "." and previous[-1] < 0):
                token(text)
                back(-1)
            else:
                here = len(tokens)
                seen = last.get(text)
                token(_IDENTIFIER)
                back(0 if seen is None else here - seen)
                last[text] = here
        elif kind == _NUM:
            token(_NUMBER)
            back(-1)
        elif kind == _STR:
            if not (tokens and tokens[-1] == _STRING):
                token(_STRING)  # adjacent strings are one literal
                back(-1)
        elif text == ";":
            if depth == 0:
                statement = _end_statement(tokens, previous, statement)
                at_start = False  # the next statement is on the same line: no indentation
            else:
                token(text)
                back(-1)
        else:
            if text in _OPEN:
                depth += 1
            elif text in _CLOSE:
                depth = max(0, depth - 1)
            token(text)
            back(-1)
    if len(tokens) > statement:
        _end_statement(tokens, previous, statement)
    tokens.extend([_DEDENT] * (len(indents) - 1))
    previous.extend([-1] * (len(indents) - 1))
    return tokens, previous


def _end_statement(tokens: list[str], previous: list[int], start: int) -> int:
    """Close the statement ``tokens[start:]``: drop it if only a string, else add ``⏎``.

    Returns the index where the next statement starts.
    """
    if len(tokens) == start:
        return start
    if tokens[start] == _STRING and all(t == _STRING for t in tokens[start:]):  # a docstring
        del tokens[start:], previous[start:]
        return start
    tokens.append(_NEWLINE)
    previous.append(-1)
    return len(tokens)


def _token_code(text: str) -> int:
    """A stable 64-bit code of a normalized token's text."""
    return int.from_bytes(hashlib.blake2b(text.encode("utf-8"), digest_size=8).digest(), "little")


def _mix(x: np.ndarray) -> np.ndarray:
    """The splitmix64 finalizer, elementwise on a ``uint64`` array (a new array)."""
    x = x ^ (x >> np.uint64(30))
    x = x * _SPLITMIX[0]
    x = x ^ (x >> np.uint64(27))
    x = x * _SPLITMIX[1]
    return x ^ (x >> np.uint64(31))


class _Lexed:
    """Normalized tokens of many cells, concatenated, with a code per distinct cell source.

    Identical sources are lexed once; token texts get their stable codes once.
    """

    def __init__(self):
        self.codes: dict[str, int] = {}
        self.cells: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def cell(self, source: str) -> tuple[np.ndarray, np.ndarray]:
        """``(codes, previous)`` arrays of one cell source (cached)."""
        found = self.cells.get(source)
        if found is None:
            tokens, previous = normalized_tokens(source)
            codes = self.codes
            for text in set(tokens):
                if text not in codes:
                    codes[text] = _token_code(text)
            found = (np.array(list(map(codes.__getitem__, tokens)), dtype=np.uint64).reshape(-1),
                     np.array(previous, dtype=np.int64).reshape(-1))
            self.cells[source] = found
        return found


def _winnowed(codes: np.ndarray, previous: np.ndarray, cell_of: np.ndarray, k: int,
              window: int, exclude: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Fingerprints of concatenated cells: ``(hashes, cell)`` of the k-grams kept.

    ``codes``, ``previous`` and ``cell_of`` are per token; ``cell_of`` is non-decreasing.
    K-grams and windows never cross two cells. The k-grams whose hash is in ``exclude``
    (sorted) are left out *before* winnowing, so that a window holding given code still
    keeps one of the student's own k-grams. The result may hold repeats.
    """
    n = codes.size - k + 1
    if n <= 0:
        return np.zeros(0, np.uint64), np.zeros(0, np.int64)
    names = (np.arange(k, dtype=np.uint64) + np.uint64(1)) * _MULTIPLIER  # V0 .. V(k-1)
    hashes = np.zeros(n, dtype=np.uint64)
    for j in range(k):
        part_codes, part_previous = codes[j:j + n], previous[j:j + n]
        back = np.where((part_previous >= 0) & (part_previous <= j), part_previous, 0)
        code = np.where(part_previous < 0, part_codes, names[back])
        hashes = hashes * _MULTIPLIER + _mix(code)
    hashes = _mix(hashes)
    kgram_cell = cell_of[:n]
    inside = kgram_cell == cell_of[k - 1:]  # the k-gram lies in one cell
    usable = inside if exclude is None or exclude.size == 0 else inside & ~np.isin(hashes, exclude)
    if window <= 1 or n < window:
        return hashes[usable], kgram_cell[usable]
    # windows of ``window`` k-grams of one cell: the rightmost smallest usable hash
    starts = n - window + 1
    whole = kgram_cell[:starts] == cell_of[window + k - 2:]
    ranked = np.where(usable, hashes, np.uint64(np.iinfo(np.uint64).max))
    view = np.lib.stride_tricks.sliding_window_view(ranked, window)[whole]
    chosen = np.flatnonzero(whole) + (window - 1 - np.argmin(view[:, ::-1], axis=1))
    chosen = chosen[usable[chosen]]
    # cells with some k-grams but no whole window keep all of their usable k-grams
    counts = np.bincount(kgram_cell[inside], minlength=int(cell_of[-1]) + 1)
    short = usable & (counts[kgram_cell] < window)
    keep = np.concatenate([chosen, np.flatnonzero(short)])
    return hashes[keep], kgram_cell[keep]


def fingerprints(source: str, *, k: int = DEFAULT_K, window: int = DEFAULT_WINDOW) -> np.ndarray:
    """The winnowed fingerprints of one piece of code.

    Parameters
    ----------
    source : str
        Python code (one cell); need not parse.
    k : int
        Tokens per k-gram (at least 1).
    window : int
        Winnowing window in k-grams (1 keeps every k-gram).

    Returns
    -------
    numpy.ndarray
        Sorted distinct ``uint64`` hashes; empty for code of fewer than ``k`` tokens. Equal
        for two sources that differ only by consistent renaming of names, literals,
        comments, docstrings, blank lines and spacing. The same in every process (no
        randomized hashing).
    """
    k, window = _check_sizes(k, window)
    codes, previous = _Lexed().cell(str(source))
    hashes, _ = _winnowed(codes, previous, np.zeros(codes.size, np.int64), k, window)
    return np.unique(hashes)


def _check_sizes(k, window) -> tuple[int, int]:
    if int(k) < 1 or int(window) < 1:
        raise ValueError(f"k and window must be at least 1, got k={k!r}, window={window!r}")
    return int(k), int(window)


# --------------------------------------------------------------------------- notebooks

def _cells(nb) -> list:
    """The cells of a notebook (a ``NotebookNode`` or a plain dict); ``[]`` if it has none."""
    try:
        cells = nb.get("cells", [])
    except AttributeError:
        return []
    return cells if isinstance(cells, list) else []


def _source(cell) -> str:
    source = cell.get("source", "") if isinstance(cell, Mapping) else ""
    if isinstance(source, list):
        source = "".join(s for s in source if isinstance(s, str))
    return source if isinstance(source, str) else ""


def code_cells(nb) -> list[tuple[int, str]]:
    """``(index, source)`` of each code cell of ``nb`` (index among all its cells)."""
    return [(i, _source(c)) for i, c in enumerate(_cells(nb))
            if isinstance(c, Mapping) and c.get("cell_type") == "code"]


def template_sources(session) -> list[str]:
    """The code whose fingerprints never count as shared: given code and solution.

    Parameters
    ----------
    session : grader.authoring.Session

    Returns
    -------
    list of str
        The code cells of the session's source notebook, those of the student notebook
        made by :func:`grader.assign.student_notebook` (or, if it cannot be made, the
        source cells without their solution blocks), and each solution block alone,
        dedented.
    """
    import textwrap

    sources = [source for _, source in code_cells(session.notebook)]
    parts = [_solution_parts(source) for source in sources]
    try:
        from grader.assign import student_notebook

        given = [source for _, source in code_cells(student_notebook(session))]
    except Exception:  # a source the student version cannot be made of: strip the blocks
        given = [outside for outside, _ in parts]
    return sources + given + [textwrap.dedent(block) for _, blocks in parts for block in blocks]


def _solution_parts(source: str) -> tuple[str, list[str]]:
    """A cell's source without its solution blocks, and each block (markers left out)."""
    from grader.authoring import BEGIN_MARKER, END_MARKER

    outside, blocks, block = [], [], None
    for line in source.split("\n"):
        text = line.strip()
        if text == BEGIN_MARKER:
            block = []
        elif text == END_MARKER:
            if block is not None:
                blocks.append("\n".join(block))
            block = None
        elif block is not None:
            block.append(line)
        else:
            outside.append(line)
    return "\n".join(outside), blocks


@dataclasses.dataclass(frozen=True)
class CellMatch:
    """Two cells, one of each submission of a pair, that share fingerprints.

    Attributes
    ----------
    first, second : int
        Index of the cell in the first and the second submission (0-based, among all the
        notebook's cells).
    score : float
        The cells' score, in [0, 1]: as for :class:`Pair`, the weighted share of the
        smaller cell's fingerprints found in the other, damped below ``min_size / 4``
        fingerprints.
    shared : int
        Fingerprints the two cells share (template and common ones left out).
    first_source, second_source : str
        The two cells' code, as handed in (escape it before showing it).
    """

    first: int
    second: int
    score: float
    shared: int
    first_source: str
    second_source: str


@dataclasses.dataclass(frozen=True)
class Pair:
    """Two submissions and how much code they share.

    Attributes
    ----------
    first, second : str
        The two student ids (``first < second``).
    score : float
        In [0, 1]: the weighted share of the smaller submission's fingerprints found in
        the other, damped below ``min_size`` fingerprints (see the module docstring); 1
        for a verbatim copy.
    shared : int
        Fingerprints found in both (template and common ones left out).
    sizes : tuple of int
        Fingerprints of the first and of the second submission (same exclusions).
    cells : tuple of CellMatch
        The matched cells, best first (at most :data:`MAX_CELL_PAIRS`).
    """

    first: str
    second: str
    score: float
    shared: int
    sizes: tuple[int, int]
    cells: tuple[CellMatch, ...] = ()


def _common_limit(common, count: int) -> int:
    common = float(common)
    if common < 1:
        return max(MIN_COMMON, int(common * count))
    return int(common)


def compare(session, submissions: Mapping, *, top: int | None = 50, k: int = DEFAULT_K,
            window: int = DEFAULT_WINDOW, min_size: int = DEFAULT_MIN_SIZE,
            common: float = DEFAULT_COMMON) -> list[Pair]:
    """Rank the pairs of submissions by the code they share.

    Parameters
    ----------
    session : grader.authoring.Session
        Its given code and solution do not count as shared (:func:`template_sources`).
    submissions : mapping of str to notebook
        Student id to notebook (an ``nbformat.NotebookNode`` or a plain dict; only its
        code cells are read).
    top : int or None
        How many pairs to return (``None``: every pair that shares something).
    k, window : int
        K-gram length (tokens) and winnowing window (k-grams); see :func:`fingerprints`.
    min_size : int
        A submission (or cell, for a quarter of it) with fewer fingerprints than this has
        its scores scaled down in proportion, so that one that wrote almost nothing of its
        own does not score high by chance.
    common : float
        A fingerprint found in more submissions than this is an idiom of the class and does
        not count. Below 1, a fraction of the submissions (never fewer than
        :data:`MIN_COMMON`).

    Returns
    -------
    list of Pair
        Pairs sharing at least one fingerprint, by decreasing score, then shared count,
        then student ids; each with its matched cells.
    """
    k, window = _check_sizes(k, window)
    students = sorted(submissions)
    lexed = _Lexed()
    template = _template_hashes(lexed, template_sources(session), k, window)
    # one concatenated token stream: every code cell of every submission
    cell_student, cell_index, cell_source = [], [], []
    parts_codes, parts_previous, lengths = [], [], []
    for number, student in enumerate(students):
        for index, source in code_cells(submissions[student]):
            codes, previous = lexed.cell(source)
            if codes.size < k:
                continue
            cell_student.append(number)
            cell_index.append(index)
            cell_source.append(source)
            parts_codes.append(codes)
            parts_previous.append(previous)
            lengths.append(codes.size)
    if not lengths:
        return []
    cell_student = np.asarray(cell_student, dtype=np.int64)
    cell_of = np.repeat(np.arange(len(lengths)), lengths)
    hashes, cells = _winnowed(np.concatenate(parts_codes), np.concatenate(parts_previous), cell_of,
                              k, window, template)
    # distinct (hash, cell) rows: the cells' fingerprints
    row_hash, row_cell = _distinct_pairs(hashes, cells)
    row_student = cell_student[row_cell]
    # distinct (hash, student): the submissions' fingerprint sets, sorted by hash
    owned_hash, owned_student = _distinct_pairs(row_hash, row_student)
    distinct, spread = np.unique(owned_hash, return_counts=True)
    keep = spread <= _common_limit(common, len(students))
    keep_hash, keep_weight = distinct[keep], _weights(spread[keep])
    counted = np.repeat(keep, spread)  # ``owned`` is sorted by hash: groups are consecutive
    owner = owned_student[counted]
    weight = np.repeat(keep_weight, spread[keep])
    sizes = np.bincount(owner, minlength=len(students))
    mass = np.bincount(owner, weights=weight, minlength=len(students))
    first, second, count, common_mass = _pair_counts(owner, spread[keep], len(students))
    score = _score(common_mass, np.minimum(mass[first], mass[second]),
                   np.minimum(sizes[first], sizes[second]), min_size)
    # students are sorted, so their numbers order them: by score, count, then ids
    order = np.lexsort((second, first, -count, -score))
    if top is not None:
        order = order[:max(0, int(top))]
    at = np.minimum(np.searchsorted(keep_hash, row_hash), max(0, keep_hash.size - 1))
    counted_rows = (keep_hash[at] == row_hash) if keep_hash.size else np.zeros(row_hash.size, bool)
    by_student = _split_rows(row_student[counted_rows], row_hash[counted_rows],
                             row_cell[counted_rows], keep_weight[at[counted_rows]], len(students))
    result = []
    for pick in order.tolist():
        a, b = int(first[pick]), int(second[pick])
        matches = _cell_matches(by_student[a], by_student[b], cell_index, cell_source,
                                max(1.0, min_size / 4))
        result.append(Pair(students[a], students[b], float(score[pick]), int(count[pick]),
                           (int(sizes[a]), int(sizes[b])), matches))
    return result


def _distinct_pairs(keys: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct ``(key, value)`` pairs, sorted by key then value (two arrays)."""
    order = np.lexsort((values, keys))
    keys, values = keys[order], values[order]
    new = np.ones(keys.size, dtype=bool)
    new[1:] = (keys[1:] != keys[:-1]) | (values[1:] != values[:-1])
    return keys[new], values[new]


def _score(common_mass, smaller_mass, smaller_size, min_size: float):
    """Weighted containment of the smaller side, damped when it holds few fingerprints.

    ``common_mass / smaller_mass`` (at most 1) times ``min(1, smaller_size / min_size)``;
    elementwise on arrays; 0 where the smaller side has no mass.
    """
    common_mass = np.asarray(common_mass, dtype=float)
    smaller_mass = np.asarray(smaller_mass, dtype=float)
    ratio = np.divide(common_mass, smaller_mass, out=np.zeros(np.broadcast(common_mass, smaller_mass).shape),
                      where=smaller_mass > 0)
    return np.minimum(1.0, ratio) * np.minimum(1.0, np.asarray(smaller_size) / max(float(min_size), 1e-12))


def _weights(spread: np.ndarray) -> np.ndarray:
    """The evidence of a fingerprint held by ``spread`` submissions: ``1 / max(spread - 1, 1)``.

    A fingerprint of one or two submissions counts fully; one of ``d`` submissions is
    evidence shared between the ``d - 1`` others each of them could have copied from, so a
    solution that several students found independently weighs little, while a verbatim
    copy of an otherwise unshared notebook still scores 1.
    """
    return 1.0 / np.maximum(spread.astype(float) - 1.0, 1.0)


def _template_hashes(lexed: _Lexed, sources: list[str], k: int, window: int) -> np.ndarray:
    """Sorted distinct hashes of every k-gram of the template (all of them, not winnowed).

    All k-grams are kept, not only the winnowed ones: which k-grams a window keeps depends
    on its neighbours, and a student's cell that keeps part of the starter code must have
    every one of its starter fingerprints recognised.
    """
    found = [np.zeros(0, np.uint64)]
    for source in sources:
        codes, previous = lexed.cell(source)
        hashes, _ = _winnowed(codes, previous, np.zeros(codes.size, np.int64), k, 1)
        found.append(hashes)
    return np.unique(np.concatenate(found))


def _pair_counts(owner: np.ndarray, group_size: np.ndarray, n: int) -> tuple:
    """Fingerprints shared by each pair of submissions, from the inverted index.

    ``owner`` lists, hash by hash, the (distinct, increasing) submissions holding each
    hash, ``group_size[i]`` of them for the ``i``-th hash. Pairs are made group size by group
    size (a matrix of owners per size, whose upper triangle gives the pairs), then counted;
    the work is the number of (hash, pair) incidences, and pairs that share nothing cost
    nothing. Returns four arrays, one entry per pair ``a < b`` sharing something: ``a``,
    ``b``, the count of shared hashes and the sum of their :func:`_weights`.
    """
    starts = np.concatenate([[0], np.cumsum(group_size)[:-1]]).astype(np.int64)
    codes, weights = [], []
    for size in np.unique(group_size):
        if size < 2:
            continue
        at = starts[group_size == size]
        members = owner[at[:, None] + np.arange(size)[None, :]]
        left, right = np.triu_indices(int(size), 1)
        found = members[:, left].ravel() * n + members[:, right].ravel()
        codes.append(found)
        weights.append(np.full(found.size, _weights(np.array([size]))[0]))
    if not codes:
        empty = np.zeros(0, np.int64)
        return empty, empty, empty, np.zeros(0)
    codes, weights = np.concatenate(codes), np.concatenate(weights)
    if n * n <= 1 << 22:  # a dense count (at most 64 MB) is faster than sorting
        count = np.bincount(codes, minlength=n * n)
        mass = np.bincount(codes, weights=weights, minlength=n * n)
        found = np.flatnonzero(count)
        count, mass = count[found], mass[found]
    else:
        found, inverse, count = np.unique(codes, return_inverse=True, return_counts=True)
        mass = np.bincount(inverse.ravel(), weights=weights, minlength=found.size)
    return found // n, found % n, count, mass


def _split_rows(student: np.ndarray, hashes: np.ndarray, cells: np.ndarray, weights: np.ndarray,
                n: int) -> list:
    """Per submission, its ``(hashes, cells, weights)`` rows sorted by hash."""
    order = np.lexsort((hashes, student))
    student, hashes, cells, weights = student[order], hashes[order], cells[order], weights[order]
    bounds = np.searchsorted(student, np.arange(n + 1))
    return [(hashes[bounds[i]:bounds[i + 1]], cells[bounds[i]:bounds[i + 1]],
             weights[bounds[i]:bounds[i + 1]]) for i in range(n)]


def _cell_matches(rows_a, rows_b, cell_index, cell_source, floor: float) -> tuple[CellMatch, ...]:
    """The cell pairs of two submissions that share fingerprints, best first."""
    hashes_a, cells_a, weights_a = rows_a
    hashes_b, cells_b, weights_b = rows_b
    if hashes_a.size == 0 or hashes_b.size == 0:
        return ()
    # join on the hash: every (cell of a, cell of b) holding the same hash
    low = np.searchsorted(hashes_b, hashes_a, side="left")
    high = np.searchsorted(hashes_b, hashes_a, side="right")
    hits = high - low
    if not hits.any():
        return ()
    left = np.repeat(cells_a, hits)
    joined_weight = np.repeat(weights_a, hits)
    offsets = np.arange(hits.sum()) - np.repeat(np.cumsum(hits) - hits, hits)
    right = cells_b[np.repeat(low, hits) + offsets]
    found, inverse, counts = np.unique(np.stack([left, right], axis=1), axis=0, return_inverse=True,
                                       return_counts=True)
    mass = np.bincount(inverse.ravel(), weights=joined_weight, minlength=len(found))
    size_a, mass_a = _cell_mass(cells_a, weights_a)
    size_b, mass_b = _cell_mass(cells_b, weights_b)
    matches = []
    for (ca, cb), count, weight in zip(found.tolist(), counts.tolist(), mass.tolist()):
        smaller = min(size_a[ca], size_b[cb])
        score = float(_score(weight, min(mass_a[ca], mass_b[cb]), smaller, floor))
        matches.append(CellMatch(int(cell_index[ca]), int(cell_index[cb]), float(score), int(count),
                                 cell_source[ca], cell_source[cb]))
    matches.sort(key=lambda m: (-m.score, -m.shared, m.first, m.second))
    return tuple(matches[:MAX_CELL_PAIRS])


def _cell_mass(cells: np.ndarray, weights: np.ndarray) -> tuple[dict, dict]:
    """Per cell of some rows: how many rows it has, and the sum of their weights."""
    found, inverse, counts = np.unique(cells, return_inverse=True, return_counts=True)
    mass = np.bincount(inverse.ravel(), weights=weights, minlength=found.size)
    return dict(zip(found.tolist(), counts.tolist())), dict(zip(found.tolist(), mass.tolist()))


# --------------------------------------------------------------------------- report

_STYLE = """<style>
body { font-family: system-ui, sans-serif; max-width: 90rem; margin: 2rem auto; padding: 0 1rem; }
table { border-collapse: collapse; width: 100%; } td, th { border: 1px solid #bbb; padding: .35rem .6rem; vertical-align: top; }
th { background: #eee; text-align: left; } td.n { text-align: right; white-space: nowrap; }
td.code { width: 50%; } pre { margin: 0; white-space: pre-wrap; overflow-wrap: anywhere; font-size: .85rem; }
</style>"""
_POLICY = "default-src 'none'; style-src 'unsafe-inline'"


def _esc(text, max_length: int | None = 200) -> str:
    """Cleaned and HTML-escaped text (:mod:`grader.report`'s), ids cut at 200 characters."""
    from grader.report import html_text as escape  # imported late: it brings nbformat in

    return escape(text, max_length)


def _code(source: str) -> str:
    """A cell's code as escaped HTML text: each line cleaned, cut at :data:`MAX_SHOWN`."""
    text = source if isinstance(source, str) else ""
    cut = len(text) > MAX_SHOWN
    lines = [clean_text(line, None) for line in text[:MAX_SHOWN].splitlines()]
    return html.escape("\n".join(lines) + ("\n…" if cut else ""), quote=True)


def _percent(x: float) -> str:
    return f"{100 * x:.0f}%"


def similarity_html(session, pairs: list[Pair], *, compared: int = 0,
                    skipped: Mapping | None = None) -> str:
    """The report page: ranked pairs, then each pair's matched cells side by side.

    Parameters
    ----------
    session : grader.authoring.Session
    pairs : list of Pair
        As :func:`compare` returns them.
    compared : int
        How many submissions were compared (shown).
    skipped : mapping of str to str, optional
        Student id to the reason a submission could not be compared (shown).

    Returns
    -------
    str
        A complete HTML page; every student id and every line of code is cleaned
        (:func:`grader.text.clean_text`) and escaped, and the page runs no script.
    """
    title = f"Session {clean_text(session.session_id, 80)} ({clean_text(session.name, 80)}): code similarity"
    out = [f"<h1>{_esc(title, None)}</h1>",
           f"<p>{compared} submission(s) compared; {len(pairs)} pair(s) shown. The score is the "
           "share of the smaller submission's code fingerprints found in the other; names, "
           "literals, comments and layout do not matter, cells may be in any order, and the "
           "given code and the instructor's solution never count as shared.</p>"]
    if skipped:
        out.append("<p>Not compared:</p><ul>")
        out += [f"<li>{_esc(student)}: {_esc(reason, 300)}</li>" for student, reason in sorted(skipped.items())]
        out.append("</ul>")
    if pairs:
        out.append("<table><tr><th>#</th><th>Student</th><th>Student</th><th>Score</th>"
                   "<th>Shared fingerprints</th><th>Matched cells</th></tr>")
        for rank, pair in enumerate(pairs, 1):
            out.append(f'<tr><td class="n"><a href="#pair-{rank}">{rank}</a></td>'
                       f"<td>{_esc(pair.first)}</td><td>{_esc(pair.second)}</td>"
                       f'<td class="n">{_percent(pair.score)}</td>'
                       f'<td class="n">{pair.shared} of {pair.sizes[0]} / {pair.sizes[1]}</td>'
                       f'<td class="n">{len(pair.cells)}</td></tr>')
        out.append("</table>")
    else:
        out.append("<p>No two submissions share code beyond the given code and the solution.</p>")
    for rank, pair in enumerate(pairs, 1):
        out.append(f'<h2 id="pair-{rank}">{rank}. {_esc(pair.first)} and {_esc(pair.second)}: '
                   f"{_percent(pair.score)}</h2>")
        out.append(f"<table><tr><th>{_esc(pair.first)}</th><th>{_esc(pair.second)}</th></tr>")
        for match in pair.cells:
            out.append(f"<tr><td>cell {match.first + 1}</td><td>cell {match.second + 1} "
                       f"({_percent(match.score)}, {match.shared} shared)</td></tr>")
            out.append(f'<tr><td class="code"><pre>{_code(match.first_source)}</pre></td>'
                       f'<td class="code"><pre>{_code(match.second_source)}</pre></td></tr>')
        out.append("</table>")
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta http-equiv="Content-Security-Policy" content="{_POLICY}">'
            f"<title>{_esc(title, None)}</title>{_STYLE}</head><body>\n"
            + "\n".join(out) + "\n</body></html>\n")


def read_folder(session, folder) -> tuple[dict, dict]:
    """Read a submissions folder as the batch does (:func:`grader.batch.submissions_of`).

    A folder :func:`grader.lms.collect` wrote is read through its manifest, so the students
    are named by their LMS ids, as in the grades; any other folder as
    :func:`grader.intake.find_submissions` finds it.

    Returns
    -------
    (dict, dict)
        Student id to notebook for the readable submissions, and student id to the reason
        for the others. ``ValueError`` if the folder itself cannot be listed.
    """
    from grader.batch import submissions_of
    from grader.intake import read_submission

    notebooks, skipped = {}, {}
    for entry in submissions_of(folder):
        if entry.path is None:
            skipped[entry.student] = entry.problem or "no notebook"
            continue
        got = read_submission(entry.path, session)
        if got.nb is None:
            skipped[entry.student] = got.error
        else:
            notebooks[entry.student] = got.nb
    return notebooks, skipped


def report(session, folder, out_html, *, top: int | None = 50, **options) -> list[Pair]:
    """Compare the submissions of ``folder`` and write the HTML report to ``out_html``.

    Parameters
    ----------
    session : grader.authoring.Session
    folder : path-like
        A submissions folder (:func:`grader.intake.find_submissions`).
    out_html : path-like
        The page to write (atomically, :func:`grader.report.write_atomically`).
    top : int or None
        Pairs shown (``None``: all that share something).
    **options
        ``k``, ``window``, ``min_size``, ``common`` of :func:`compare`.

    Returns
    -------
    list of Pair
        The pairs shown, best first.
    """
    from grader.report import write_atomically

    notebooks, skipped = read_folder(session, folder)
    pairs = compare(session, notebooks, top=top, **options)
    write_atomically(out_html, similarity_html(session, pairs, compared=len(notebooks), skipped=skipped))
    return pairs


def main_similarity(argv: list[str] | None = None) -> int:
    """The ``similarity`` command: ``python -m grader similarity SESSION SUBMISSIONS --out FILE [--top N]``.

    Returns
    -------
    int
        0 when the report was written, 2 for usage errors (unknown session, missing
        folder, bad option), 1 when the report cannot be written.
    """
    parser = argparse.ArgumentParser(
        prog="python -m grader similarity",
        description="Rank the pairs of submissions of one session by the code they share "
                    "(names, literals, comments and cell order do not matter; the given code "
                    "and the solution do not count) and write an HTML report.")
    parser.add_argument("session", help="session id (H01) or notebook name (bakery)")
    parser.add_argument("submissions", type=Path,
                        help="folder of <student>.ipynb files or <student>/<any>.ipynb folders")
    parser.add_argument("--out", type=Path, required=True, help="the HTML page to write")
    parser.add_argument("--top", type=int, default=50, help="pairs shown (default 50)")
    parser.add_argument("--solutions", type=Path, default=None,
                        help="folder of the session sources (default ./solutions)")
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return 0 if exc.code == 0 else 2
    if args.top < 1:
        parser.print_usage(sys.stderr)
        print("error: --top must be at least 1", file=sys.stderr)
        return 2
    from grader.cli import find_session

    session = find_session(args.session, args.solutions)
    if session is None:
        return 2
    if not args.submissions.is_dir():
        print(f"error: submissions folder {args.submissions} does not exist", file=sys.stderr)
        return 2
    try:
        pairs = report(session, args.submissions, args.out, top=args.top)
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"error: cannot write {args.out}: {exc}", file=sys.stderr)
        return 1
    best = f"; highest score {_percent(pairs[0].score)}" if pairs else ""
    print(f"compared the submissions of {session.session_id}: {len(pairs)} pair(s) shown{best}; "
          f"see {args.out}")
    return 0
