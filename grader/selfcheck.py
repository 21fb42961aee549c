"""The student's self-check: public checks only, answered in plain words.

The setup cell of a student notebook builds the checker from the notebook's public specs,
written there as one compressed line (:func:`encode_specs`), and its own namespace::

    check = make_checker("<the encoded specs>", globals())
    check("q1")      # True when the public checks of q1 pass; prints why or why not
    check()          # every question

``make_checker(SPECS, globals())`` does the same from the list of specs itself.

A spec is ``{"id", "kind", "name", "points", "tolerance", "public"}`` where ``public``
may give the expected ``type``, ``shape`` (``None`` for any length), ``range``
(``[low, high]``, ``None`` for no bound), for a multiple-choice value question ``choices``
(the allowed answers, public by nature) and, for a function question, ``cases``: source
of small public calls ``[(args_tuple, expected), ...]``. The checker knows nothing else:
no graded answer and no hidden input ever reaches the student's notebook, so it cannot
reveal one. It never raises: a mistake in the student's code is reported, not thrown.
"""

from __future__ import annotations

import base64
import builtins
import copy
import json
import math
import zlib

import numpy as np

from grader.authoring import final_expression_program
from grader.compare import same_value
from grader.extract import encode_value

_WANTED = {
    "float": "a number",
    "int": "a whole number",
    "bool": "True or False",
    "str": "a string",
    "array": "a numpy array",
    "policy": "a numpy array of integers (action indices)",
    "distribution": "a law (an object with atoms and probs, such as a Distribution)",
}


def _clip(text: str, limit: int) -> str:
    text = " ".join(text.split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _short(x, limit: int = 70) -> str:
    try:
        text = repr(x.item() if isinstance(x, np.generic) else x)
    except Exception:
        text = f"<{type(x).__name__}>"
    return _clip(text, limit)


def _describe(x) -> str:
    if isinstance(x, np.ndarray):
        return f"an array of shape {x.shape} and dtype {x.dtype}"
    if isinstance(x, (bool, np.bool_)):
        return f"the bool {x}"
    return f"a {type(x).__name__} ({_short(x, 40)})"


def _is_number(x) -> bool:
    if isinstance(x, np.ndarray):
        return x.ndim == 0 and x.dtype.kind in "iuf"
    return isinstance(x, (int, float, np.integer, np.floating)) and not isinstance(x, (bool, np.bool_))


def _has_law(x) -> bool:
    try:
        return hasattr(x, "atoms") and hasattr(x, "probs")
    except Exception:
        return False


def _type_ok(x, wanted: str) -> bool:
    if wanted == "float":
        return _is_number(x)
    if wanted == "int":
        return _is_number(x) and (float(x).is_integer() or not math.isfinite(float(x)))
    if wanted == "bool":
        return isinstance(x, (bool, np.bool_))
    if wanted == "str":
        return isinstance(x, str)
    if wanted == "array":
        return isinstance(x, np.ndarray)
    if wanted == "policy":
        return isinstance(x, np.ndarray) and x.dtype.kind in "iu"
    if wanted == "distribution":
        return _has_law(x)
    return True


def _is_choice(x, choice) -> bool:
    """Whether ``x`` is the allowed answer ``choice`` (a str, an int or a bool)."""
    if isinstance(choice, str):
        return isinstance(x, str) and x == choice                 # numpy's str_ is a str too
    if isinstance(choice, bool):
        return isinstance(x, (bool, np.bool_)) and bool(x) == choice
    return _is_number(x) and float(x) == choice


def _spec_problems(x, public: dict, what: str, tol: float) -> tuple[list[str], list[str]]:
    """Problems of ``x`` against the public type, shape and range; and what passed."""
    problems, passed = [], []
    wanted = public.get("type")
    if wanted is not None:
        if not _type_ok(x, wanted):
            return [f"{what} should be {_WANTED[wanted]}, but it is {_describe(x)}"], passed
        passed.append(_WANTED[wanted])
    choices = public.get("choices")
    if choices is not None:
        if not any(_is_choice(x, c) for c in choices):
            return [f"{what} should be one of {', '.join(map(repr, choices))}, "
                    f"but it is {_describe(x)}"], passed
        passed.append("one of the choices")
    if _is_number(x) and math.isnan(float(x)):
        problems.append(f"{what} is NaN")
    shape = public.get("shape")
    if shape is not None and isinstance(x, np.ndarray):
        if x.ndim != len(shape) or any(w is not None and w != d for w, d in zip(shape, x.shape)):
            wanted_shape = "(" + ", ".join("any" if w is None else str(w) for w in shape) + ")"
            problems.append(f"{what} has shape {x.shape}, but the expected shape is {wanted_shape}")
        else:
            passed.append(f"shape {x.shape}")
    values = None
    if _has_law(x):
        atoms = np.asarray(x.atoms, dtype=float)
        probs = np.asarray(x.probs, dtype=float)
        if atoms.shape != probs.shape or atoms.ndim != 1:
            problems.append(f"{what} should have atoms and probs of one length")
        elif np.any(probs < -tol) or abs(float(probs.sum()) - 1.0) > tol:
            problems.append(f"the probabilities of {what} should be >= 0 and sum to 1 (they sum to {probs.sum():.6g})")
        values = atoms
    elif _is_number(x) or (isinstance(x, np.ndarray) and x.dtype.kind in "iuf"):
        values = np.asarray(x, dtype=float)
        if values.ndim and np.isnan(values).any():
            problems.append(f"{what} contains NaN")
    bounds = public.get("range")
    if bounds is not None and values is not None and values.size:
        low = -math.inf if bounds[0] is None else bounds[0]
        high = math.inf if bounds[1] is None else bounds[1]
        finite = values[~np.isnan(values)]
        if finite.size and (finite.min() < low or finite.max() > high):
            problems.append(f"{what} should lie in [{bounds[0]}, {bounds[1]}], but it reaches "
                            f"{finite.min():.6g} .. {finite.max():.6g}")
        else:
            passed.append(f"within [{bounds[0]}, {bounds[1]}]")
    return problems, passed


def _public_cases(source: str) -> list[tuple[tuple, dict, object]]:
    scope = {"__builtins__": builtins, "np": np, "numpy": np, "math": math}
    exec(final_expression_program(source, "_cases"), scope)
    cases = []
    for args, expected in scope["_cases"]:
        if isinstance(args, dict):
            cases.append((tuple(args.get("args", ())), dict(args.get("kwargs", {})), expected))
        else:
            cases.append((tuple(args), {}, expected))
    return cases


def _call_text(name: str, args: tuple, kwargs: dict) -> str:
    parts = [_short(a, 40) for a in args] + [f"{k}={_short(v, 40)}" for k, v in kwargs.items()]
    return f"{name}({', '.join(parts)})"


class Checker:
    """Callable ``check(qid)`` over a notebook namespace, knowing only the public specs.

    Parameters
    ----------
    specs : list of dict
        One public spec per question (see the module docstring).
    namespace : dict
        The notebook's global namespace (``globals()`` in the setup cell), read at each call.
    """

    def __init__(self, specs, namespace):
        self._specs = {spec["id"]: spec for spec in specs}
        self._namespace = namespace

    def __repr__(self) -> str:
        return f"check(question_id) for questions {', '.join(self._specs)}"

    def __call__(self, qid: str | None = None) -> bool:
        """Run the public checks of question ``qid`` (all questions when omitted), print the verdict."""
        if qid is None:
            return all([self(q) for q in self._specs])
        if qid not in self._specs:
            print(f"There is no question {qid!r} here; the questions are {', '.join(self._specs)}.")
            return False
        try:
            ok, message = self._check(self._specs[qid])
        except KeyboardInterrupt:
            ok, message = False, "interrupted before the end of the check."
        except BaseException as exc:  # the check must never raise on a student's mistake
            ok, message = False, f"the check could not finish: {type(exc).__name__}: {_clip(str(exc), 120)}"
        print(f"{qid}: {message}")
        return ok

    def _check(self, spec: dict) -> tuple[bool, str]:
        name, public = spec["name"], spec.get("public", {})
        if name not in self._namespace:
            return False, f"`{name}` is not defined yet: run the question's cell (and the cells above it)."
        value = self._namespace[name]
        if spec["kind"] == "value":
            return self._check_value(name, value, public, spec.get("tolerance", {}))
        return self._check_function(name, value, public, spec.get("tolerance", {}))

    @staticmethod
    def _check_value(name, value, public, tolerance) -> tuple[bool, str]:
        if value is None:
            return False, f"`{name}` is still None: replace the placeholder by your answer and run the cell."
        tol = tolerance.get("atol", 1e-9) + tolerance.get("rtol", 1e-6)
        problems, passed = _spec_problems(value, public, f"`{name}`", tol)
        if problems:
            return False, "; ".join(problems) + "."
        checked = ", ".join(["defined"] + passed)
        return True, f"`{name}` passes the public checks ({checked}). Your grade comes from other, hidden checks."

    @staticmethod
    def _check_function(name, function, public, tolerance) -> tuple[bool, str]:
        if not callable(function):
            return False, f"`{name}` should be a function, but it is {_describe(function)}."
        if "cases" not in public:
            return True, f"`{name}` is a function; there are no public cases to try it on."
        rtol, atol = tolerance.get("rtol", 1e-6), tolerance.get("atol", 1e-9)
        cases = _public_cases(public["cases"])
        shown = {k: v for k, v in public.items() if k != "cases"}
        for args, kwargs, expected in cases:
            call = _call_text(name, args, kwargs)
            try:
                result = function(*copy.deepcopy(args), **copy.deepcopy(kwargs))
            except NotImplementedError:
                return False, f"`{name}` still raises NotImplementedError: write its body in place of the placeholder."
            except Exception as exc:
                return False, f"`{call}` raised {type(exc).__name__}: {_clip(str(exc), 120)}"
            problems, _ = _spec_problems(result, shown, f"the result of `{call}`", atol + rtol)
            if problems:
                return False, "; ".join(problems) + "."
            ok, why = same_value(encode_value(result), encode_value(expected), rtol=rtol, atol=atol,
                                 policy=public.get("type") == "policy")
            if not ok:
                return False, f"`{call}` returned {_short(result)}, but {_short(expected)} was expected ({why})."
        return True, (f"`{name}` passes the {len(cases)} public case{'s' if len(cases) != 1 else ''}. "
                      "Your grade comes from other, hidden calls.")


def encode_specs(specs) -> str:
    """The public specs as one line of text: JSON, zlib-compressed, base85 (no quote, no backslash).

    Encoding is deterministic (sorted keys), so a regenerated notebook is byte-identical.
    """
    text = json.dumps(list(specs), sort_keys=True, separators=(",", ":"), ensure_ascii=False)
    return base64.b85encode(zlib.compress(text.encode("utf-8"), 9)).decode("ascii")


def decode_specs(encoded: str) -> list[dict]:
    """The list of specs written by :func:`encode_specs`.

    Raises
    ------
    ValueError
        If the text is not such an encoding.
    """
    try:
        specs = json.loads(zlib.decompress(base64.b85decode(encoded.strip())).decode("utf-8"))
    except (ValueError, TypeError, zlib.error) as exc:
        raise ValueError(f"not an encoding of self-check specs: {exc}") from None
    if not isinstance(specs, list) or not all(isinstance(s, dict) and "id" in s for s in specs):
        raise ValueError("not an encoding of self-check specs: expected a list of specs with ids")
    return specs


def make_checker(specs, namespace) -> Checker:
    """Build the notebook's ``check`` function (see ``Checker``) from a list of specs or their encoding."""
    if isinstance(specs, str):
        specs = decode_specs(specs)
    return Checker(specs, namespace)
