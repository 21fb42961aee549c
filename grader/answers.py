"""Reading the answers inside the student's kernel, with references the notebook cannot reach.

This module runs in the graded kernel. The launcher (:mod:`grader.kernel`) imports it before
any student code runs, so everything it uses is bound at that moment:

- its builtins are a private snapshot of the ``builtins`` module (:data:`_BUILTINS`), so a
  notebook that binds ``list``, ``map``, ``repr`` or ``len`` at top level, or even patches the
  ``builtins`` module, changes nothing here;
- the numpy functions and types it needs are bound to private names at import;
- it never uses the ``json`` module (it writes its own JSON), nor ``sys.stdout``: the answers
  travel back in the reply to a message of the grader's own type (see :func:`install`), not
  through a cell, so no IPython input transformer, event hook, display hook or stdout wrapper
  of the notebook sees the request or touches the reply.

The answers are one line ``<nonce><json><nonce>`` (schema in :mod:`grader.extract`). Of an
exception raised by student code only the class name is kept, and only when it is one of
Python's built-in exception classes: a class made up by the notebook could carry text built
from the hidden inputs it received.
"""

from __future__ import annotations

import builtins as _builtins_module

# A private snapshot of the builtins: functions of this module look their builtins up here.
_BUILTINS = dict(_builtins_module.__dict__)
globals()["__builtins__"] = _BUILTINS

import copy as _copy  # noqa: E402
import io as _io  # noqa: E402
import math as _math  # noqa: E402
import re as _re  # noqa: E402
import signal as _signal  # noqa: E402
import sys as _sys  # noqa: E402

try:  # numpy is optional for the encoder, but every session uses it
    import numpy as _np
except Exception:  # pragma: no cover - numpy is a dependency of the kit
    _np = None

if _np is not None:
    _ndarray, _bool_, _integer, _floating = _np.ndarray, _np.bool_, _np.integer, _np.floating
    _asarray, _isfinite, _int64, _float64 = _np.asarray, _np.isfinite, _np.int64, _np.float64
    _np_all = _np.all
else:  # pragma: no cover
    _ndarray = _bool_ = _integer = _floating = type(None)

_deepcopy = _copy.deepcopy
_setitimer, _signal_fn, _SIGALRM, _ITIMER_REAL = (
    _signal.setitimer, _signal.signal, _signal.SIGALRM, _signal.ITIMER_REAL)
_SIG_DFL = _signal.SIG_DFL
_INF = _math.inf
_SPECIALS = _re.compile(r'[^\x20\x21\x23-\x5b\x5d-\x7e]')
_NAME_CHARS = _re.compile(r"[^A-Za-z0-9_.]")
#: Names of Python's built-in exception classes: the only exception names an answer may carry.
BUILTIN_EXCEPTIONS = frozenset(name for name, value in _BUILTINS.items()
                               if isinstance(value, type) and issubclass(value, BaseException))


class _Refused(Exception):
    pass


class _Timeout(BaseException):
    pass


def _escape(match) -> str:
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


def quoted(s: str) -> str:
    """``s`` as a JSON string literal (ASCII only; lone surrogates kept as escapes)."""
    return '"' + _SPECIALS.sub(_escape, s) + '"'


def _real(x: float) -> str:
    if x != x:
        return '"nan"'
    if x == _INF:
        return '"inf"'
    if x == -_INF:
        return '"-inf"'
    return repr(x)


#: What an exception of a class the notebook made is called in every message.
OWN_CLASS = "an exception of its own class"


def exception_name(exc) -> str:
    """The class name of ``exc`` if it is a built-in exception class, else :data:`OWN_CLASS`."""
    cls = type(exc)
    name = cls.__name__ if isinstance(cls.__name__, str) else ""
    if name in BUILTIN_EXCEPTIONS and _BUILTINS.get(name) is cls:
        return name
    return OWN_CLASS


def type_name(obj) -> str:
    """A short, cleaned class name of ``obj`` (for messages about namespace values)."""
    name = type(obj).__name__
    return _NAME_CHARS.sub("", name if isinstance(name, str) else "")[:60] or "object"


def encode_value(obj, caps) -> str:
    """Encode ``obj`` as the JSON text of one answer; failures give an ``"error"`` answer.

    Parameters
    ----------
    obj : object
        The value (``None``, bool, int, float, str, numpy array or scalar, an object with
        ``atoms`` and ``probs``, and lists, tuples and dicts of those).
    caps : tuple of int
        ``(max_depth, max_items, max_str)``: nesting levels, numbers in total, characters
        of one string.

    Returns
    -------
    str
        JSON text of the answer (see :mod:`grader.extract` for the schema).
    """
    max_depth, max_items, max_str = caps
    count = [0]
    active = set()

    def text(s):
        if len(s) > max_str:
            raise _Refused("a string longer than %d characters" % max_str)
        return quoted(s)

    def integer(v):
        if not -(2**63) <= v < 2**63:
            raise _Refused("an integer that does not fit in 64 bits")
        return str(v)

    def tick(n):
        count[0] += n
        if count[0] > max_items:
            raise _Refused("more than %d numbers" % max_items)

    def array(a):
        if a.size > max_items:
            raise _Refused("an array of %d entries (at most %d)" % (a.size, max_items))
        kind = a.dtype.kind
        flat = a.reshape(-1)
        if kind == "b":
            dtype, data = "bool", ",".join("true" if v else "false" for v in flat.tolist())
        elif kind in "iu":
            if kind == "u" and a.size and int(flat.max()) >= 2**63:
                raise _Refused("an unsigned integer array with entries beyond int64")
            dtype, data = "int64", ",".join(map(str, flat.astype(_int64).tolist()))
        elif kind == "f":
            values = flat.astype(_float64).tolist()
            finite = bool(_np_all(_isfinite(flat)))
            dtype, data = "float64", ",".join(map(repr if finite else _real, values))
        else:
            raise _Refused("an array of dtype %s (only bool, integer and float arrays)" % a.dtype)
        tick(a.size)
        shape = ",".join(str(int(d)) for d in a.shape)
        return '{"type":"array","dtype":"%s","shape":[%s],"data":[%s]}' % (dtype, shape, data)

    def law(x):
        try:
            atoms, probs = getattr(x, "atoms"), getattr(x, "probs")
        except Exception:
            return None
        atoms = _asarray(atoms, dtype=_float64)
        probs = _asarray(probs, dtype=_float64)
        if atoms.ndim != 1 or probs.shape != atoms.shape:
            raise _Refused("a law whose atoms and probs are not two 1-D arrays of one length")
        if atoms.size > max_items:
            raise _Refused("a law with more than %d atoms" % max_items)
        tick(2 * atoms.size)
        return '{"type":"distribution","atoms":[%s],"probs":[%s]}' % (
            ",".join(map(_real, atoms.tolist())), ",".join(map(_real, probs.tolist())))

    def encode(x, depth):
        if depth > max_depth:
            raise _Refused("values nested more than %d levels deep" % max_depth)
        t = type(x)
        if x is None:
            return '{"type":"none"}'
        if t is bool or issubclass(t, _bool_):
            tick(1)
            return '{"type":"bool","value":%s}' % ("true" if x else "false")
        if issubclass(t, (int, _integer)):
            tick(1)
            return '{"type":"int","value":%s}' % integer(int(x))
        if issubclass(t, (float, _floating)):
            tick(1)
            return '{"type":"float","value":%s}' % _real(float(x))
        if issubclass(t, str):
            tick(1)
            return '{"type":"str","value":%s}' % text(str.__str__(x))
        if issubclass(t, _ndarray):
            return array(_asarray(x))
        if not issubclass(t, (list, tuple, dict)):
            encoded = law(x) if _np is not None else None
            if encoded is not None:
                return encoded
            raise _Refused("a value of type %s" % type_name(x))
        if id(x) in active:
            raise _Refused("a container that contains itself")
        if len(x) > max_items:
            raise _Refused("a container of more than %d items" % max_items)
        active.add(id(x))
        try:
            if issubclass(t, dict):
                pieces = []
                for key, value in dict.items(x):
                    if type(key) is not str:
                        raise _Refused("a dict with a key that is not a string")
                    pieces.append(text(key) + ":" + encode(value, depth + 1))
                return '{"type":"dict","items":{%s}}' % ",".join(pieces)
            items = list.__iter__(x) if issubclass(t, list) else tuple.__iter__(x)
            return '{"type":"list","items":[%s]}' % ",".join(encode(v, depth + 1) for v in items)
        finally:
            active.discard(id(x))

    try:
        return encode(obj, 0)
    except _Refused as exc:
        reason = "unsupported answer: %s" % exc.args[0]
    except RecursionError:
        reason = "unsupported answer: values nested too deeply"
    except Exception as exc:
        reason = "reading the value raised %s" % exception_name(exc)
    return '{"type":"error","message":%s}' % quoted(reason)


class _Sink(_io.TextIOBase):
    """A text stream that discards everything (student prints during the hidden calls)."""

    def write(self, s):
        return len(s)


def extract(namespace, plan, nonce, caps, call_timeout, budget) -> str:
    """Read every answer of ``plan`` from ``namespace``; return the framed answer line.

    Parameters
    ----------
    namespace : dict
        The notebook's global namespace.
    plan : list of (str, str, str, str or None)
        ``(question id, kind, name, hidden-calls program)`` per question; ``kind`` is
        ``"value"`` or ``"function"``; the program (function questions) is Python source
        whose final expression is bound to ``_calls``: a list of argument tuples or of
        ``{"args": ..., "kwargs": ...}`` dicts.
    nonce : str
        Frames the line.
    caps : tuple of int
        See :func:`encode_value`.
    call_timeout : float or None
        Seconds of each hidden call and of reading each value (SIGALRM, main thread only).
    budget : int
        Characters the answers may take in total; an answer that would cross it becomes
        an error.

    Returns
    -------
    str
        ``nonce + '{"version":1,"answers":{...}}' + nonce``.
    """
    state = {"armed": False, "stop": False}

    def on_alarm(signum, frame):
        if state["armed"]:
            raise _Timeout()

    def error(message, kind="error"):
        return '{"type":"%s","message":%s}' % (kind, quoted(message))

    installed = timed = False
    previous = None
    if call_timeout is not None and call_timeout > 0:
        try:
            previous = _signal_fn(_SIGALRM, on_alarm)
            installed = timed = True
        except Exception:  # not in the main thread, or no SIGALRM on this platform
            pass

    def guarded(fn):
        try:
            try:
                if timed:
                    state["armed"] = True
                    _setitimer(_ITIMER_REAL, call_timeout, 0.05)
                return "ok", fn()
            finally:
                state["armed"] = False
                if timed:
                    _setitimer(_ITIMER_REAL, 0)
        except _Timeout:
            return "timeout", None
        except KeyboardInterrupt:
            state["stop"] = True
            return "interrupted", None
        except BaseException as exc:
            return "error", exc

    def build_calls(program):
        scope = {"__builtins__": dict(_BUILTINS), "np": _np, "numpy": _np, "math": _math}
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
        status, copied = guarded(lambda: _deepcopy((args, kwargs)))
        if status == "ok":
            args, kwargs = copied
        status, result = guarded(lambda: function(*args, **kwargs))
        if status == "ok":
            status, result = guarded(lambda: encode_value(result, caps))
            if status == "ok":
                return result, False
        if status == "timeout":
            return error("timed out after %g s" % call_timeout), True
        if status == "interrupted":
            return error("interrupted"), True
        return error("raised %s" % exception_name(result)), False

    def function_answer(function, program):
        status, calls = guarded(lambda: build_calls(program))
        if status != "ok":
            why = exception_name(calls) if status == "error" else status
            return error("the grader could not build the hidden calls (%s)" % why)
        results, stopped = [], False
        for args, kwargs in calls:
            if stopped or state["stop"]:
                results.append(error("not run after an earlier call timed out"))
                continue
            text, stopped = one_call(function, args, kwargs)
            results.append(text)
        return '{"type":"calls","results":[%s]}' % ",".join(results)

    out, err = _sys.stdout, _sys.stderr
    _sys.stdout = _sys.stderr = _Sink()
    answers, used = [], 0
    try:
        for qid, kind, name, program in plan:
            if state["stop"]:
                text = error("not extracted: the kernel was interrupted")
            elif name not in namespace:
                text = error("`%s` is not defined" % name, "missing")
            elif kind == "value":
                value = namespace[name]
                status, text = guarded(lambda: encode_value(value, caps))
                if status != "ok":
                    text = error("reading `%s` %s" % (name, "timed out" if status == "timeout"
                                                      else "failed"))
            else:
                function = namespace[name]
                if not callable(function):
                    text = error("`%s` is not a function (it is a %s)" % (name, type_name(function)))
                else:
                    text = function_answer(function, program)
            if used + len(text) > budget:
                text = error("the answer is too large (%d bytes; %d left of the limit)"
                             % (len(text), budget - used))
            used += len(text)
            answers.append(quoted(qid) + ":" + text)
    finally:
        _sys.stdout, _sys.stderr = out, err
        if installed:
            _setitimer(_ITIMER_REAL, 0)
            _signal_fn(_SIGALRM, _SIG_DFL if previous is None else previous)
    return nonce + '{"version":1,"answers":{%s}}' % ",".join(answers) + nonce


#: The message type of the grader's request, and of the kernel's reply.
REQUEST = "grader_answers_request"
REPLY = "grader_answers_reply"


def install(kernel) -> None:
    """Register the answers request on ``kernel`` (an ipykernel kernel), before student code.

    The request's content holds ``plan``, ``nonce``, ``caps``, ``call_timeout`` and
    ``budget`` (see :func:`extract`); the reply's content is ``{"text": <answer line>}``.
    The handler runs in the kernel's main thread like an execute request, on the notebook's
    namespace as the cells left it; it bypasses IPython's cell machinery altogether.
    """
    shell, session = kernel.shell, kernel.session
    send = session.send

    def handle(stream, ident, parent):
        content = parent.get("content", {})
        try:
            line = extract(shell.user_ns, [tuple(item) for item in content["plan"]],
                           str(content["nonce"]), tuple(content["caps"]),
                           content.get("call_timeout"), int(content["budget"]))
        except BaseException as exc:  # a malformed request: say so, never die here
            line = "error: %s" % exception_name(exc)
        send(stream, REPLY, {"text": line}, parent, ident=ident)

    kernel.shell_handlers[REQUEST] = handle
