"""Answers out of the student's kernel, as size-capped and schema-checked JSON.

Two halves:

- *kernel side*: ``extraction_source(session, nonce)`` is the code of one cell appended
  after a submission's cells. It reads every value question's name from the final
  namespace, calls every function question's function on its hidden calls, and prints one
  line ``<nonce><json><nonce>``. It encodes with its own small JSON writer (the ``json``
  module of the kernel is never used, so patching it changes nothing), discards whatever
  the student's code prints meanwhile, gives each hidden call a time budget, and copies
  the arguments of each call so that a function that mutates its inputs cannot disturb
  the next call. Messages it writes are the grader's own words; of an exception raised by
  student code only the class name is kept.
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
error. The nonce is random per run and appears nowhere before the extraction cell runs,
so a second framed line can only come from code that dug the nonce out of the running
extraction; rather than guess which line is genuine, none is accepted.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import math
import re
import secrets
from functools import lru_cache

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


# ---------------------------------------------------------------------------------------
# Kernel side. These two functions are shipped as source into the student's kernel, so
# they must be self-contained: imports inside, no reference to this module's globals.
# ---------------------------------------------------------------------------------------

def _grader_encode_value(obj, caps):
    """Encode ``obj`` as the JSON text of one answer; failures give an "error" answer."""
    import math
    import re
    try:
        import numpy as np
    except Exception:
        np = None
    max_depth, max_items, max_str = caps
    count = [0]
    active = set()
    specials = re.compile(r'[^\x20\x21\x23-\x5b\x5d-\x7e]')

    class Refused(Exception):
        pass

    def escape(match):
        c = match.group()
        if c == '"':
            return '\\"'
        if c == "\\":
            return "\\\\"
        code = ord(c)
        if code > 0xFFFF:
            code -= 0x10000
            return "\\u%04x\\u%04x" % (0xD800 + (code >> 10), 0xDC00 + (code & 0x3FF))
        return "\\u%04x" % code

    def text(s):
        if len(s) > max_str:
            raise Refused("a string longer than %d characters" % max_str)
        return '"' + specials.sub(escape, s) + '"'

    def real(x):
        if x != x:
            return '"nan"'
        if x == math.inf:
            return '"inf"'
        if x == -math.inf:
            return '"-inf"'
        return repr(x)

    def integer(v):
        if not -(2**63) <= v < 2**63:
            raise Refused("an integer that does not fit in 64 bits")
        return str(v)

    def tick(n):
        count[0] += n
        if count[0] > max_items:
            raise Refused("more than %d numbers" % max_items)

    def array(a):
        if a.size > max_items:
            raise Refused("an array of %d entries (at most %d)" % (a.size, max_items))
        kind = a.dtype.kind
        flat = a.reshape(-1)
        if kind == "b":
            dtype, data = "bool", ",".join("true" if v else "false" for v in flat.tolist())
        elif kind in "iu":
            if kind == "u" and a.size and int(flat.max()) >= 2**63:
                raise Refused("an unsigned integer array with entries beyond int64")
            dtype, data = "int64", ",".join(map(str, flat.astype(np.int64).tolist()))
        elif kind == "f":
            values = flat.astype(np.float64).tolist()
            finite = bool(np.isfinite(flat).all())
            dtype, data = "float64", ",".join(map(repr if finite else real, values))
        else:
            raise Refused("an array of dtype %s (only bool, integer and float arrays)" % a.dtype)
        tick(a.size)
        shape = ",".join(str(int(d)) for d in a.shape)
        return '{"type":"array","dtype":"%s","shape":[%s],"data":[%s]}' % (dtype, shape, data)

    def law_parts(x):
        try:
            atoms, probs = getattr(x, "atoms"), getattr(x, "probs")
        except Exception:
            return None
        return atoms, probs

    def law(atoms, probs):
        atoms = np.asarray(atoms, dtype=np.float64)
        probs = np.asarray(probs, dtype=np.float64)
        if atoms.ndim != 1 or probs.shape != atoms.shape:
            raise Refused("a law whose atoms and probs are not two 1-D arrays of one length")
        if atoms.size > max_items:
            raise Refused("a law with more than %d atoms" % max_items)
        tick(2 * atoms.size)
        return '{"type":"distribution","atoms":[%s],"probs":[%s]}' % (
            ",".join(map(real, atoms.tolist())), ",".join(map(real, probs.tolist())))

    def encode(x, depth):
        if depth > max_depth:
            raise Refused("values nested more than %d levels deep" % max_depth)
        t = type(x)
        if x is None:
            return '{"type":"none"}'
        if t is bool or (np is not None and issubclass(t, np.bool_)):
            tick(1)
            return '{"type":"bool","value":%s}' % ("true" if x else "false")
        if issubclass(t, int) or (np is not None and issubclass(t, np.integer)):
            tick(1)
            return '{"type":"int","value":%s}' % integer(int(x))
        if issubclass(t, float) or (np is not None and issubclass(t, np.floating)):
            tick(1)
            return '{"type":"float","value":%s}' % real(float(x))
        if issubclass(t, str):
            tick(1)
            return '{"type":"str","value":%s}' % text(str.__str__(x))
        if np is not None and issubclass(t, np.ndarray):
            return array(np.asarray(x))
        if not issubclass(t, (list, tuple, dict)):
            parts = law_parts(x)
            if parts is not None and np is not None:
                return law(*parts)
            raise Refused("a value of type %s" % t.__name__[:60])
        if id(x) in active:
            raise Refused("a container that contains itself")
        if len(x) > max_items:
            raise Refused("a container of more than %d items" % max_items)
        active.add(id(x))
        try:
            if issubclass(t, dict):
                pieces = []
                for key, value in dict.items(x):
                    if type(key) is not str:
                        raise Refused("a dict with a key that is not a string")
                    pieces.append(text(key) + ":" + encode(value, depth + 1))
                return '{"type":"dict","items":{%s}}' % ",".join(pieces)
            items = list.__iter__(x) if issubclass(t, list) else tuple.__iter__(x)
            return '{"type":"list","items":[%s]}' % ",".join(encode(v, depth + 1) for v in items)
        finally:
            active.discard(id(x))

    try:
        return encode(obj, 0)
    except Refused as exc:
        reason = "unsupported answer: %s" % exc
    except RecursionError:
        reason = "unsupported answer: values nested too deeply"
    except Exception as exc:
        reason = "reading the value raised %s" % re.sub(r"[^A-Za-z0-9_.]", "", type(exc).__name__)[:60]
    return '{"type":"error","message":%s}' % text(reason)


def _grader_run_extraction(namespace, plan, nonce, caps, call_timeout, budget, encode):
    """Extract every answer of ``plan`` from ``namespace`` and print the framed JSON line."""
    import builtins
    import copy
    import io
    import math
    import re
    import signal
    import sys
    try:
        import numpy as np
    except Exception:
        np = None

    class Timeout(BaseException):
        pass

    class Sink(io.TextIOBase):
        def write(self, s):
            return len(s)

    def escape(match):
        code = ord(match.group())
        if code > 0xFFFF:
            code -= 0x10000
            return "\\u%04x\\u%04x" % (0xD800 + (code >> 10), 0xDC00 + (code & 0x3FF))
        return "\\u%04x" % code

    def quoted(s):
        return '"' + re.sub(r'[^\x20\x21\x23-\x5b\x5d-\x7e]', escape, s) + '"'

    def error(message, kind="error"):
        return '{"type":"%s","message":%s}' % (kind, quoted(message))

    def class_name(obj):
        return re.sub(r"[^A-Za-z0-9_.]", "", type(obj).__name__)[:60] or "object"

    state = {"armed": False, "stop": False}

    def on_alarm(signum, frame):
        if state["armed"]:
            raise Timeout()

    installed = timed = False
    if call_timeout is not None and call_timeout > 0:
        try:
            previous = signal.signal(signal.SIGALRM, on_alarm)
            installed = timed = True
        except Exception:  # not in the main thread, or no SIGALRM on this platform
            pass

    def guarded(fn):
        try:
            try:
                if timed:
                    state["armed"] = True
                    signal.setitimer(signal.ITIMER_REAL, call_timeout, 0.05)
                return "ok", fn()
            finally:
                state["armed"] = False
                if timed:
                    signal.setitimer(signal.ITIMER_REAL, 0)
        except Timeout:
            return "timeout", None
        except KeyboardInterrupt:
            state["stop"] = True
            return "interrupted", None
        except BaseException as exc:
            return "error", exc

    def build_calls(program):
        scope = {"__builtins__": builtins, "np": np, "numpy": np, "math": math}
        exec(program, scope)
        calls = scope["_calls"]
        if type(calls) not in (list, tuple):
            raise TypeError("hidden calls must be a list")
        normal = []
        for item in calls:
            if type(item) is tuple:
                normal.append((item, {}))
            elif type(item) is dict and set(item) <= {"args", "kwargs"}:
                normal.append((tuple(item.get("args", ())), dict(item.get("kwargs", {}))))
            else:
                raise TypeError("a hidden call is neither an args tuple nor an args/kwargs dict")
        return normal

    def one_call(function, args, kwargs):
        status, copied = guarded(lambda: copy.deepcopy((args, kwargs)))
        if status == "ok":
            args, kwargs = copied
        status, result = guarded(lambda: function(*args, **kwargs))
        if status == "ok":
            status, result = guarded(lambda: encode(result, caps))
            if status == "ok":
                return result, False
        if status == "timeout":
            return error("timed out after %g s" % call_timeout), True
        if status == "interrupted":
            return error("interrupted"), True
        return error("raised %s" % class_name(result)), False

    def function_answer(function, program):
        status, calls = guarded(lambda: build_calls(program))
        if status != "ok":
            why = class_name(calls) if status == "error" else status
            return error("the grader could not build the hidden calls (%s)" % why)
        results, stopped = [], False
        for args, kwargs in calls:
            if stopped or state["stop"]:
                results.append(error("not run after an earlier call timed out"))
                continue
            text, stopped = one_call(function, args, kwargs)
            results.append(text)
        return '{"type":"calls","results":[%s]}' % ",".join(results)

    out, err = sys.stdout, sys.stderr
    sys.stdout = sys.stderr = Sink()
    answers, used = [], 0
    try:
        for qid, kind, name, program in plan:
            if state["stop"]:
                text = error("not extracted: the kernel was interrupted")
            elif name not in namespace:
                text = error("`%s` is not defined" % name, "missing")
            elif kind == "value":
                value = namespace[name]
                status, text = guarded(lambda: encode(value, caps))
                if status != "ok":
                    text = error("reading `%s` %s" % (name, "timed out" if status == "timeout" else "failed"))
            else:
                function = namespace[name]
                if not callable(function):
                    text = error("`%s` is not a function (it is a %s)" % (name, class_name(function)))
                else:
                    text = function_answer(function, program)
            if used + len(text) > budget:
                text = error("the answer is too large (%d bytes; %d left of the limit)" % (len(text), budget - used))
            used += len(text)
            answers.append(quoted(qid) + ":" + text)
    finally:
        sys.stdout, sys.stderr = out, err
        if installed:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, signal.SIG_DFL if previous is None else previous)
    document = '{"version":1,"answers":{%s}}' % ",".join(answers)
    out.write("\n" + nonce + document + nonce + "\n")
    out.flush()


@lru_cache(maxsize=1)
def _kernel_code() -> str:
    return inspect.getsource(_grader_encode_value) + "\n\n" + inspect.getsource(_grader_run_extraction)


def extraction_fingerprint() -> str:
    """SHA-256 (hex) of the kernel-side extraction code and its caps (for caching references)."""
    data = _kernel_code() + repr((MAX_DEPTH, MAX_ITEMS, MAX_STR, SCHEMA_VERSION))
    return hashlib.sha256(data.encode("utf-8")).hexdigest()


def new_nonce() -> str:
    """A fresh random nonce (32 hex digits) for one run."""
    return secrets.token_hex(16)


def _check_nonce(nonce) -> None:
    if not isinstance(nonce, str) or not _NONCE.fullmatch(nonce):
        raise ValueError("the nonce must be 16 to 128 characters among letters, digits, '-' and '_'")


def extraction_source(session: Session, nonce: str, *, call_timeout: float = DEFAULT_CALL_TIMEOUT,
                      max_bytes: int = DEFAULT_MAX_BYTES) -> str:
    """Code of the extraction cell appended after a submission's cells.

    Parameters
    ----------
    session : Session
        Gives the questions, their names and hidden calls (the cell contains the hidden
        calls: it must never be shown to a student).
    nonce : str
        Random per run (see ``new_nonce``); frames the output line.
    call_timeout : float
        Time budget in seconds of each hidden call (and of reading each value); once a call
        of a question times out, its remaining calls are not run. So the whole cell takes at
        most about ``call_timeout`` times the number of questions beyond normal work.
    max_bytes : int
        The answer line is kept under this size: an answer that would cross it is
        replaced by an error.

    Returns
    -------
    str
        Python source of one cell. It leaves no name behind in the namespace.
    """
    _check_nonce(nonce)
    plan = [
        (q.id, q.kind, q.name,
         final_expression_program(q.hidden_calls, "_calls") if q.kind == "function" else None)
        for q in session.questions
    ]
    budget = max_bytes - 2 * len(nonce) - 64
    caps = (MAX_DEPTH, MAX_ITEMS, MAX_STR)
    call = (f"_grader_run_extraction(globals(), {plan!r}, {nonce!r}, {caps!r}, "
            f"{float(call_timeout)!r}, {budget!r}, _grader_encode_value)")
    cleanup = ('globals().pop("_grader_encode_value", None)\n'
               'globals().pop("_grader_run_extraction", None)')
    header = "# Answer extraction (added by the grader)\n"
    return header + _kernel_code() + "\n\n" + call + "\n" + cleanup + "\n"


def encode_value(obj) -> dict:
    """Encode ``obj`` in this process exactly as the kernel side would (an answer dict)."""
    return json.loads(_grader_encode_value(obj, (MAX_DEPTH, MAX_ITEMS, MAX_STR)))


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
        ``{question id: answer}`` for every question of the session, in session order.
        A question whose answer is absent or malformed gets ``{"type": "error", ...}``;
        with no framed line, with two or more, or with an unreadable one, every question
        gets an error saying why. Never raises for bad ``text``.
    """
    _check_nonce(nonce)

    def every(message):
        return {q.id: {"type": "error", "message": message} for q in session.questions}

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
    for q in session.questions:
        raw = document["answers"].get(q.id)
        if raw is None:
            answers[q.id] = {"type": "error", "message": "no answer was extracted for this question"}
            continue
        try:
            answers[q.id] = validate_answer(raw, q.kind)
        except (ValueError, RecursionError) as exc:
            answers[q.id] = {"type": "error", "message": f"invalid answer data: {exc}"[:MAX_MESSAGE]}
    return answers
