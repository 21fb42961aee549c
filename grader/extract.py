"""Answers out of the student's kernel, as size-capped and schema-checked JSON.

Two halves:

- *kernel side* (:mod:`grader.answers`, loaded by the kernel's launcher before any student
  code): on the grader's request (:func:`answers_request`, sent after the last cell) it
  reads every value question's name from the final namespace, calls every function
  question's function on its hidden calls, and replies with one line
  ``<nonce><json><nonce>``. It encodes with its own small JSON writer, discards whatever the
  student's code prints meanwhile, gives each hidden call a time budget, and copies the
  arguments of each call so that a function that mutates its inputs cannot disturb the
  next call. Messages it writes are the grader's own words; of an exception raised by
  student code only the class name is kept, and only for Python's built-in exceptions.
- *grader side*: ``parse_answers(text, nonce, session)`` finds that line and checks every
  answer against the schema below. It never raises on bad input: a malformed answer
  becomes ``{"type": "error", "message": ...}`` for its question. Nothing is unpickled or
  evaluated.

Answer schema (one JSON object per answer)::

    {"type": "none"}
    {"type": "bool" | "int" | "float" | "str", "value": ...}   floats may be "nan", "inf", "-inf"
    {"type": "array", "dtype": "float64" | "int64" | "bool", "shape": [...], "data": [...]}
    {"type": "distribution", "atoms": [...], "probs": [...]}     any object with atoms and probs
    {"type": "list", "items": [...]}                             lists and tuples
    {"type": "dict", "items": {str: value}}
    {"type": "calls", "results": [value | {"type": "error", "message": str}]}   function questions
    {"type": "missing", "message": str}   {"type": "error", "message": str}

Framing: when the text holds no framed line, or more than one, every question gets an
error. The nonce is random per run and travels only in the grader's request, which no cell,
hook or transformer of the notebook sees; a second framed line could only come from code
that dug the nonce out of the running extraction, and rather than guess which line is
genuine, none is accepted.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import secrets
from pathlib import Path

from grader import answers as kernel_side
from grader.authoring import Session, final_expression_program

MAX_DEPTH = 16              # nesting levels of lists and dicts inside one answer
MAX_ITEMS = 1_000_000       # numbers (array entries, scalars, strings) in one answer
MAX_STR = 100_000           # characters of one string
MAX_CALLS = 1_000           # hidden calls of one function question
MAX_MESSAGE = 500           # characters of an error message
DEFAULT_MAX_BYTES = 16 * 2**20
DEFAULT_CALL_TIMEOUT = 10.0
SCHEMA_VERSION = 1

_NONCE = re.compile(r"[A-Za-z0-9_-]{16,128}")
_INT64 = (-(2**63), 2**63)


def new_nonce() -> str:
    """A fresh random nonce (32 hex digits) for one run."""
    return secrets.token_hex(16)


def _check_nonce(nonce) -> None:
    if not isinstance(nonce, str) or not _NONCE.fullmatch(nonce):
        raise ValueError("the nonce must be 16 to 128 characters among letters, digits, '-' and '_'")


def extraction_fingerprint() -> str:
    """SHA-256 (hex) of the kernel-side code (:mod:`grader.answers`) and the caps.

    Part of the key of cached reference answers: a change of how answers are read
    recomputes them.
    """
    source = Path(kernel_side.__file__).read_bytes()
    caps = repr((MAX_DEPTH, MAX_ITEMS, MAX_STR, SCHEMA_VERSION)).encode()
    return hashlib.sha256(source + caps).hexdigest()


def answers_request(session: Session, nonce: str, *, call_timeout: float = DEFAULT_CALL_TIMEOUT,
                    max_bytes: int = DEFAULT_MAX_BYTES) -> dict:
    """Content of the grader's answers request (:data:`grader.answers.REQUEST`).

    Parameters
    ----------
    session : Session
        Gives the questions, their names and hidden calls (the request holds the hidden
        calls: it never reaches a student, nor any cell, hook or output of the notebook).
    nonce : str
        Random per run (see :func:`new_nonce`); frames the answer line.
    call_timeout : float
        Time budget in seconds of each hidden call (and of reading each value); once a call
        of a question times out, its remaining calls are not run. So the extraction takes
        at most about ``call_timeout`` times the number of questions beyond normal work.
    max_bytes : int
        The answer line is kept under this size: an answer that would cross it is
        replaced by an error.

    Returns
    -------
    dict
        JSON content: ``plan``, ``nonce``, ``caps``, ``call_timeout``, ``budget``.
    """
    _check_nonce(nonce)
    plan = [
        [q.id, q.kind, q.name,
         final_expression_program(q.hidden_calls, "_calls") if q.kind == "function" else None]
        for q in session.automatic_questions
    ]
    return {"plan": plan, "nonce": nonce, "caps": [MAX_DEPTH, MAX_ITEMS, MAX_STR],
            "call_timeout": float(call_timeout), "budget": max_bytes - 2 * len(nonce) - 64}


def extraction_source(session: Session, nonce: str, *, call_timeout: float = DEFAULT_CALL_TIMEOUT,
                      max_bytes: int = DEFAULT_MAX_BYTES) -> str:
    """Code of a cell that prints the answer line of the namespace it runs in.

    The same extraction as the kernel's answers request (see :func:`answers_request`), as
    code to run in a plain interpreter or an ordinary kernel where ``grader`` is importable
    (a debugging aid, and the tests' way to run the kernel side in-process). The grader
    itself never appends this cell to a submission. It leaves no name behind.
    """
    request = answers_request(session, nonce, call_timeout=call_timeout, max_bytes=max_bytes)
    arguments = ", ".join(repr(request[k]) for k in ("plan", "nonce", "caps", "call_timeout",
                                                       "budget"))
    return ("# Answer extraction (added by the grader)\n"
            "print('\\n' + __import__('grader.answers', fromlist=['extract'])"
            f".extract(globals(), {arguments}))\n")


def encode_value(obj) -> dict:
    """Encode ``obj`` in this process exactly as the kernel side would (an answer dict)."""
    return json.loads(kernel_side.encode_value(obj, (MAX_DEPTH, MAX_ITEMS, MAX_STR)))


# ---------------------------------------------------------------------------------------
# Grader side.
# ---------------------------------------------------------------------------------------

class _Invalid(ValueError):
    pass


def _no_duplicates(pairs):
    result = {}
    for key, value in pairs:
        if key in result:
            raise _Invalid(f"duplicate key {key[:40]!r}")
        result[key] = value
    return result


def _reject_constant(name):
    raise _Invalid(f"bare {name} is not allowed (write it as a string)")


def _keys(v: dict, expected: set, what: str) -> None:
    if set(v) != expected:
        extra, missing = sorted(set(v) - expected), sorted(expected - set(v))
        raise _Invalid(f"{what}: unexpected keys {extra}" if extra else f"{what}: missing keys {missing}")


def _is_int(x) -> bool:
    return type(x) is int and _INT64[0] <= x < _INT64[1]


def _is_real(x) -> bool:
    return (type(x) is float and math.isfinite(x)) or _is_int(x) or x in ("nan", "inf", "-inf")


_ELEMENT = {"float64": _is_real, "int64": _is_int, "bool": lambda x: type(x) is bool}


def _value(v, depth: int, count: list, allow_error: bool = False) -> None:
    if depth > MAX_DEPTH:
        raise _Invalid(f"nested more than {MAX_DEPTH} levels deep")
    if type(v) is not dict or type(v.get("type")) is not str:
        raise _Invalid("every value must be an object with a string 'type'")
    kind = v["type"]
    if kind == "none":
        _keys(v, {"type"}, kind)
        count[0] += 1
    elif kind in ("bool", "int", "float", "str"):
        _keys(v, {"type", "value"}, kind)
        ok = {"bool": lambda x: type(x) is bool, "int": _is_int, "float": _is_real,
              "str": lambda x: type(x) is str and len(x) <= MAX_STR}[kind]
        if not ok(v["value"]):
            raise _Invalid(f"a {kind} with a wrong value")
        count[0] += 1
    elif kind == "array":
        _keys(v, {"type", "dtype", "shape", "data"}, kind)
        shape, data, dtype = v["shape"], v["data"], v["dtype"]
        if dtype not in _ELEMENT:
            raise _Invalid(f"array dtype {str(dtype)[:20]!r}")
        if type(shape) is not list or len(shape) > 32 or not all(_is_int(d) and d >= 0 for d in shape):
            raise _Invalid("array shape must be a list of non-negative ints")
        size = 1
        for d in shape:
            size = min(size * d, MAX_ITEMS + 1)
        if type(data) is not list or len(data) != size or size > MAX_ITEMS:
            raise _Invalid("array data length does not match its shape (or is too large)")
        if not all(map(_ELEMENT[dtype], data)):
            raise _Invalid(f"array data that are not all {dtype}")
        count[0] += size
    elif kind == "distribution":
        _keys(v, {"type", "atoms", "probs"}, kind)
        atoms, probs = v["atoms"], v["probs"]
        if type(atoms) is not list or type(probs) is not list or len(atoms) != len(probs):
            raise _Invalid("a law needs atoms and probs lists of one length")
        if len(atoms) > MAX_ITEMS or not all(map(_is_real, atoms)) or not all(map(_is_real, probs)):
            raise _Invalid("a law with atoms or probs that are not numbers")
        count[0] += 2 * len(atoms)
    elif kind in ("list", "dict"):
        _keys(v, {"type", "items"}, kind)
        items = v["items"]
        if type(items) is not (list if kind == "list" else dict):
            raise _Invalid(f"{kind} items of the wrong kind")
        for item in (items if kind == "list" else items.values()):
            _value(item, depth + 1, count)
    elif kind == "error" and allow_error:
        _keys(v, {"type", "message"}, kind)
        if type(v["message"]) is not str:
            raise _Invalid("an error message must be a string")
        v["message"] = v["message"][:MAX_MESSAGE]
    else:
        raise _Invalid(f"unknown value type {kind[:20]!r}")
    if count[0] > MAX_ITEMS:
        raise _Invalid(f"more than {MAX_ITEMS} numbers")


def validate_answer(answer, kind: str) -> dict:
    """Check one answer against the schema; return it (messages capped) or raise ``ValueError``.

    Parameters
    ----------
    answer : object
        A decoded JSON value.
    kind : {"value", "function"}
        The question's kind: a function question's answer is ``calls``, a value question's
        answer is a value; both may be ``missing`` or ``error``.
    """
    if type(answer) is not dict:
        raise _Invalid("an answer must be an object")
    if answer.get("type") in ("missing", "error"):
        _keys(answer, {"type", "message"}, answer["type"])
        if type(answer["message"]) is not str:
            raise _Invalid("a message must be a string")
        answer["message"] = answer["message"][:MAX_MESSAGE]
    elif kind == "function":
        if answer.get("type") != "calls":
            raise _Invalid("a function question's answer must be 'calls'")
        _keys(answer, {"type", "results"}, "calls")
        results = answer["results"]
        if type(results) is not list or len(results) > MAX_CALLS:
            raise _Invalid(f"calls results must be a list of at most {MAX_CALLS}")
        for result in results:
            _value(result, 0, [0], allow_error=True)
    elif kind == "value":
        _value(answer, 0, [0])
    else:
        raise ValueError(f"unknown question kind {kind!r}")
    return answer


def parse_answers(text: str, nonce: str, session: Session,
                  max_bytes: int = DEFAULT_MAX_BYTES) -> dict[str, dict]:
    """Read the answers that the extraction cell printed.

    Parameters
    ----------
    text : str
        The stdout of the extraction cell (other lines may surround the framed one).
    nonce : str
        The nonce given to ``extraction_source`` for this run.
    session : Session
        The questions expected.
    max_bytes : int
        A framed line longer than this is refused.

    Returns
    -------
    dict
        ``{question id: answer}`` for every question the grader scores (not the manual
        ones), in session order.
        A question whose answer is absent or malformed gets ``{"type": "error", ...}``;
        with no framed line, with two or more, or with an unreadable one, every question
        gets an error saying why. Never raises for bad ``text``.
    """
    _check_nonce(nonce)

    def every(message):
        return {q.id: {"type": "error", "message": message} for q in session.automatic_questions}

    if isinstance(text, bytes):
        text = text.decode("utf-8", "replace")
    framed = [line.rstrip("\r") for line in str(text).split("\n") if line.startswith(nonce)]
    if not framed:
        return every("no answers came out of the notebook: the kernel died or its last cell "
                     "did not finish")
    if len(framed) > 1:
        return every(f"{len(framed)} answer lines instead of one: the output was tampered with, "
                     "so none is accepted")
    line = framed[0]
    if len(line.encode("utf-8", "surrogatepass")) > max_bytes:
        return every(f"the answers are larger than {max_bytes} bytes")
    if len(line) < 2 * len(nonce) or not line.endswith(nonce):
        return every("the answer line is cut short")
    try:
        document = json.loads(line[len(nonce):-len(nonce)], object_pairs_hook=_no_duplicates,
                              parse_constant=_reject_constant)
    except (ValueError, RecursionError):
        return every("the answer line is not valid JSON")
    if (type(document) is not dict or set(document) != {"version", "answers"}
            or type(document["version"]) is not int or document["version"] != SCHEMA_VERSION
            or type(document["answers"]) is not dict):
        return every("the answer line does not have the expected layout")
    answers = {}
    for q in session.automatic_questions:
        raw = document["answers"].get(q.id)
        if raw is None:
            answers[q.id] = {"type": "error", "message": "no answer was extracted for this question"}
            continue
        try:
            answers[q.id] = validate_answer(raw, q.kind)
        except (ValueError, RecursionError) as exc:
            answers[q.id] = {"type": "error", "message": f"invalid answer data: {exc}"[:MAX_MESSAGE]}
    return answers
