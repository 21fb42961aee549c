"""Score one answer against its reference, in the grader's own process.

Both sides are answer dicts of the schema in ``grader.extract``. The rules:

- numbers (``int`` or ``float``, or 0-d arrays) are compared with the question's tolerance,
  ``|x - r| <= atol + rtol * |r|``; NaN equals NaN only when both are NaN; an ``int``
  answer is accepted for a ``float`` reference and the other way round; a bool is not a
  number;
- arrays: the shape must match; booleans are compared exactly; a *policy* (public type
  ``"policy"``) must be an integer array equal entry by entry; other numeric arrays are
  compared entrywise with the tolerance (integers accepted where floats are expected, and
  a list of numbers is read as an array);
- laws (``distribution``): the answer must be a probability vector (within the
  probability tolerance ``atol + rtol``), then its CDF G and the reference's F must satisfy
  ``F(x - d) - p <= G(x) <= F(x + d) + p`` for every x, with the atom tolerance
  ``d = atol + rtol * max|atoms|`` and ``p = atol + rtol``: atoms closer than ``d`` count as
  one (so split or unsorted atoms do not matter);
- strings and bools exactly; lists item by item, dicts key by key;
- function questions earn ``points * (correct calls) / (hidden calls)``; a call is correct
  when its result matches the reference's, or when both raised the same exception class.

Messages describe the student's answer in words and counts, never a reference value or a
hidden input. For a function question this holds by construction: its message is built
only from fixed wording, counts, the question's own (public) name and, at most, the name of
an exception class that belongs to :data:`BUILTIN_EXCEPTIONS` (the classes of Python's
``builtins`` that subclass ``BaseException``); any other class name, which a student could
build from the arguments of the hidden call (``raise type("E" + str(args), ...)``), is
shown as "an exception of its own class". No text of the answer (a returned value, a
message written in the student's kernel) is ever quoted for a function question. Messages
of value questions describe the student's own value (its type, shape, how many entries
differ), which the student computed without any hidden input.
"""

from __future__ import annotations

import re
from collections import Counter

import numpy as np

from grader.answers import BUILTIN_EXCEPTIONS, OWN_CLASS
from grader.authoring import DEFAULT_TOLERANCE, Question

_NUMBER_TYPES = ("int", "float")
_CLASS_WORD = re.compile(r"raised ([A-Za-z_][A-Za-z0-9_]*)")


def _real(x) -> float:
    return float(x)  # also reads the strings "nan", "inf", "-inf" of the schema


def _describe(v: dict) -> str:
    kind = v.get("type")
    if kind == "array":
        return f"an array of shape {tuple(v['shape'])}"
    if kind == "list":
        return f"a list of {len(v['items'])} items"
    return {"none": "None", "bool": "a bool", "int": "an int", "float": "a float", "str": "a string",
            "distribution": "a law (atoms and probs)", "dict": "a dict"}.get(kind, f"a {kind}")


def _number(v: dict) -> float | None:
    if v["type"] in _NUMBER_TYPES:
        return _real(v["value"])
    if v["type"] == "array" and v["shape"] == [] and v["dtype"] != "bool":
        return _real(v["data"][0])
    return None


def _leaves_to_array(v: dict):
    """A list (of lists) of numbers or of bools as an array; None when it is not one."""
    def plain(item):
        if item["type"] == "list":
            return [plain(i) for i in item["items"]]
        if item["type"] == "int":
            return item["value"]
        if item["type"] == "float":
            return _real(item["value"])
        if item["type"] == "bool":
            return item["value"]
        raise ValueError
    try:
        values = plain(v)
        array = np.array(values)
    except (ValueError, OverflowError):
        return None
    return array if array.dtype.kind in "bif" else None


def _array(v: dict):
    """The answer as a numpy array (arrays, numbers and lists of numbers); None otherwise."""
    if v["type"] == "array":
        dtype = {"float64": np.float64, "int64": np.int64, "bool": np.bool_}[v["dtype"]]
        data = [_real(x) for x in v["data"]] if v["dtype"] == "float64" else v["data"]
        return np.array(data, dtype=dtype).reshape(v["shape"])
    if v["type"] in _NUMBER_TYPES:
        return np.array(v["value"] if v["type"] == "int" else _real(v["value"]))
    if v["type"] == "list":
        return _leaves_to_array(v)
    return None


def _same_array(answer: dict, reference: dict, rtol: float, atol: float, policy: bool, shape_hint):
    a, r = _array(answer), _array(reference)
    if a is None:
        return False, f"expected an array, got {_describe(answer)}"
    if a.shape != r.shape:
        hint = f" {tuple(shape_hint)}" if shape_hint is not None else ""
        return False, f"the array has shape {a.shape}, not the expected shape{hint}"
    if r.dtype == np.bool_ or a.dtype == np.bool_:
        if a.dtype != r.dtype:
            return False, "expected booleans" if r.dtype == np.bool_ else "expected numbers, got booleans"
        bad = int(np.count_nonzero(a != r))
    elif policy:
        if a.dtype.kind != "i":
            return False, "a policy must be an array of integers (action indices)"
        bad = int(np.count_nonzero(a != r))
    else:
        bad = int(np.count_nonzero(~np.isclose(a, r, rtol=rtol, atol=atol, equal_nan=True)))
    if bad:
        return False, f"{bad} of {a.size} entries differ from the expected ones beyond the tolerance"
    return True, "correct"


def _cdf(atoms: np.ndarray, cumulative: np.ndarray, x: np.ndarray) -> np.ndarray:
    index = np.searchsorted(atoms, x, side="right") - 1
    return np.where(index >= 0, cumulative[np.maximum(index, 0)], 0.0)


def _same_law(answer: dict, reference: dict, rtol: float, atol: float):
    ax = np.array([_real(x) for x in answer["atoms"]], dtype=float)
    ap = np.array([_real(x) for x in answer["probs"]], dtype=float)
    rx = np.array([_real(x) for x in reference["atoms"]], dtype=float)
    rp = np.array([_real(x) for x in reference["probs"]], dtype=float)
    p_tol = atol + rtol
    if ax.size == 0 or not np.all(np.isfinite(ax)) or not np.all(np.isfinite(ap)):
        return False, "the law's atoms and probabilities must be finite numbers (and at least one)"
    if np.any(ap < -p_tol):
        return False, "the law has negative probabilities"
    if abs(ap.sum() - 1.0) > p_tol:
        return False, f"the law's probabilities sum to {ap.sum():.6g}, not 1"
    d = atol + rtol * float(np.max(np.abs(rx))) if rx.size else atol
    order_a, order_r = np.argsort(ax, kind="stable"), np.argsort(rx, kind="stable")
    ax, ap, rx, rp = ax[order_a], ap[order_a], rx[order_r], rp[order_r]
    g_cum, f_cum = np.cumsum(ap), np.cumsum(rp)
    f_at_atoms = _cdf(rx, f_cum, rx)  # F at its own jumps, exactly (no x + d - d rounding)
    # Both sides are step functions: it is enough to test where either of them jumps.
    ok = (np.all(_cdf(ax, g_cum, ax) <= _cdf(rx, f_cum, ax + d) + p_tol)
          and np.all(_cdf(ax, g_cum, rx - d) <= f_at_atoms + p_tol)
          and np.all(f_at_atoms - p_tol <= _cdf(ax, g_cum, rx + d))
          and np.all(_cdf(rx, f_cum, ax - d) - p_tol <= _cdf(ax, g_cum, ax)))
    return (True, "correct") if ok else (False, "the law differs from the expected one beyond the tolerance")


def same_value(answer: dict, reference: dict, *, rtol: float = DEFAULT_TOLERANCE["rtol"],
               atol: float = DEFAULT_TOLERANCE["atol"], policy: bool = False,
               shape_hint=None) -> tuple[bool, str]:
    """Compare two encoded values.

    Parameters
    ----------
    answer, reference : dict
        Answer dicts (``grader.extract`` schema); ``reference`` must be a plain value.
    rtol, atol : float
        Tolerances (see the module docstring).
    policy : bool
        Compare integer arrays exactly and require integers in the answer.
    shape_hint : sequence of int, optional
        A public shape that may be quoted in the message.

    Returns
    -------
    (bool, str)
        Whether they match, and a reason in words that quotes no reference value.

    Raises
    ------
    ValueError
        If the reference is not a value (an error, a missing answer, calls).
    """
    kind, got = reference.get("type"), answer.get("type")
    if got in ("missing", "error"):
        return False, answer["message"]
    if got == "none" and kind != "none":
        return False, "the answer is None (is the placeholder still there?)"
    if kind == "none":
        return (True, "correct") if got == "none" else (False, f"expected None, got {_describe(answer)}")
    if kind in _NUMBER_TYPES:
        x = _number(answer)
        if x is None:
            return False, f"expected a number, got {_describe(answer)}"
        if np.isclose(x, _number(reference), rtol=rtol, atol=atol, equal_nan=True):
            return True, "correct"
        return False, "the number differs from the expected one beyond the tolerance"
    if kind in ("bool", "str"):
        if got != kind:
            return False, f"expected {_describe(reference)}, got {_describe(answer)}"
        return (True, "correct") if answer["value"] == reference["value"] else (False, f"not the expected {kind}")
    if kind == "array" or (kind == "list" and got == "array" and _leaves_to_array(reference) is not None):
        return _same_array(answer, reference, rtol, atol, policy, shape_hint)
    if kind == "distribution":
        if got != "distribution":
            return False, f"expected a law (an object with atoms and probs), got {_describe(answer)}"
        return _same_law(answer, reference, rtol, atol)
    if kind == "list":
        if got != "list" or len(answer["items"]) != len(reference["items"]):
            return False, f"expected a list of {len(reference['items'])} items, got {_describe(answer)}"
        for i, (a, r) in enumerate(zip(answer["items"], reference["items"])):
            ok, why = same_value(a, r, rtol=rtol, atol=atol, policy=policy)
            if not ok:
                return False, f"item {i}: {why}"
        return True, "correct"
    if kind == "dict":
        if got != "dict":
            return False, f"expected a dict, got {_describe(answer)}"
        if set(answer["items"]) != set(reference["items"]):
            return False, "the dict's keys are not the expected ones"
        for key in sorted(reference["items"]):
            ok, why = same_value(answer["items"][key], reference["items"][key], rtol=rtol, atol=atol, policy=policy)
            if not ok:
                return False, f"entry {key!r}: {why}"
        return True, "correct"
    raise ValueError(f"the reference is not a value (type {kind!r})")


def exception_words(name) -> str:
    """``name`` if it is a built-in exception class name, else :data:`grader.answers.OWN_CLASS`."""
    return name if isinstance(name, str) and name in BUILTIN_EXCEPTIONS else OWN_CLASS


def _message(answer) -> str:
    message = answer.get("message") if isinstance(answer, dict) else None
    return message if isinstance(message, str) else ""


def _outcome(answer) -> str:
    """What a failed call did, for comparing with the reference (never shown to anyone)."""
    if not isinstance(answer, dict) or answer.get("type") != "error":
        return "value"
    return _message(answer).split(":")[0]


def _failure(answer) -> str:
    """A short category for a failed call, in fixed wording (see the module docstring)."""
    if not isinstance(answer, dict) or answer.get("type") != "error":
        return "wrong result"
    message = _message(answer)
    if message.startswith("raised "):
        match = _CLASS_WORD.match(message)
        return "raised " + exception_words(match.group(1) if match else None)
    for prefix, words in (("timed out", "timed out"), ("not run", "not run after a timeout"),
                          ("interrupted", "interrupted"),
                          ("unsupported answer", "result of an unsupported type"),
                          ("reading the value", "result that could not be read")):
        if message.startswith(prefix):
            return words
    return "failed"


#: Fixed wording for a function question whose answer is an error, by start of its message.
_FUNCTION_ERRORS = (
    ("no answers came out", "no answers came out of the notebook: the kernel died or its "
                            "last cell did not finish"),
    ("the answers are larger", "the answers are too large"),
    ("the answer line", "the answers could not be read"),
    ("the answer is too large", "the answer is too large"),
    ("the grader could not build", "the grader could not run the hidden calls"),
    ("not extracted", "not extracted: the kernel was interrupted"),
    ("no answer was extracted", "no answer was extracted for this question"),
    ("invalid answer data", "the answer data are invalid"),
)


def _function_error(question: Question, answer: dict) -> str:
    """The message of a function question whose answer is ``missing`` or ``error``."""
    name = question.name if isinstance(question.name, str) and question.name.isidentifier() \
        else "the function"
    if answer.get("type") == "missing":
        return f"missing: `{name}` is not defined"
    message = _message(answer)
    if "answer lines instead of one" in message:
        return "error: several answer lines: the output was tampered with, so none is accepted"
    if message.startswith("`") and "is not a function" in message:
        return f"error: `{name}` is not a function"
    for prefix, words in _FUNCTION_ERRORS:
        if message.startswith(prefix):
            return f"error: {words}"
    return "error: no usable answer for this function"


def _matches(answer: dict, reference: dict, rtol: float, atol: float, policy: bool) -> bool:
    """Whether a call's result matches the reference's (a malformed result does not)."""
    try:
        return bool(same_value(answer, reference, rtol=rtol, atol=atol, policy=policy)[0])
    except (KeyError, TypeError, ValueError, IndexError, OverflowError):
        return False


def score(question: Question, answer: dict, reference: dict) -> tuple[float, str]:
    """Points earned by ``answer`` and a message for the student.

    Parameters
    ----------
    question : Question
        Gives the kind, points, tolerance and public type.
    answer, reference : dict
        Validated answer dicts (``grader.extract.parse_answers``); for a function question
        both are ``calls``.

    Returns
    -------
    (float, str)
        Points in ``[0, question.points]`` and a message; the message never quotes a
        hidden input nor a reference value. For a function question it is made only of
        fixed wording, counts, the question's name and built-in exception class names
        (see the module docstring); an answer that is an error or is missing gets one of a
        fixed set of sentences, whatever its message said.

    Raises
    ------
    ValueError
        If the reference itself is unusable (the solution failed on this question).
    """
    rtol = question.tolerance.get("rtol", DEFAULT_TOLERANCE["rtol"])
    atol = question.tolerance.get("atol", DEFAULT_TOLERANCE["atol"])
    policy = question.public.get("type") == "policy"
    shape_hint = question.public.get("shape")
    if reference.get("type") in ("missing", "error"):
        raise ValueError(f"question {question.id}: the reference answer is unusable: {reference.get('message')}")
    kind = answer.get("type")
    if question.kind != "value" and kind in ("missing", "error"):
        return 0.0, _function_error(question, answer)
    if kind == "missing":
        return 0.0, f"missing: {answer['message']}"
    if kind == "error":
        return 0.0, f"error: {answer['message']}"
    if question.kind == "value":
        if reference.get("type") == "calls":
            raise ValueError(f"question {question.id}: a value question with a 'calls' reference")
        ok, why = same_value(answer, reference, rtol=rtol, atol=atol, policy=policy, shape_hint=shape_hint)
        return (float(question.points), "correct") if ok else (0.0, f"incorrect: {why}")
    expected = reference.get("results") if reference.get("type") == "calls" else None
    if not expected:
        raise ValueError(f"question {question.id}: the reference has no hidden call results")
    results = answer.get("results") if kind == "calls" else None
    if not isinstance(results, list) or len(results) != len(expected):
        return 0.0, "error: the answer does not hold one result per hidden call"
    right, failures = 0, Counter()
    for got, want in zip(results, expected):
        if not isinstance(got, dict):
            ok = False
        elif want.get("type") == "error":
            ok = got.get("type") == "error" and _outcome(got) == _outcome(want)
        else:
            ok = got.get("type") != "error" and _matches(got, want, rtol, atol, policy)
        if ok:
            right += 1
        else:
            failures[_failure(got)] += 1
    n = len(expected)
    message = f"{right} of {n} hidden calls correct"
    if failures:
        message += ": " + ", ".join(f"{count} {what}" for what, count in sorted(failures.items()))
    return float(question.points) * right / n, message
