"""Answer extraction: the kernel-side cell and the grader-side parser."""

import contextlib
import io
import json
import math
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from nbformat import v4

from grader.authoring import parse_session
from grader.extract import (
    MAX_DEPTH,
    MAX_STR,
    encode_value,
    extraction_fingerprint,
    extraction_source,
    new_nonce,
    parse_answers,
)


def session_of(values=(), functions=None):
    """A session with value questions v0, v1 ... and function questions given as {name: hidden source}."""
    cells, n = [], 0
    for name in values:
        cells.append(v4.new_code_cell("", metadata={"grader": {"id": f"v{n}", "kind": "value", "name": name,
                                                               "points": 1}}))
        n += 1
    for name, hidden in (functions or {}).items():
        cells.append(v4.new_code_cell("", metadata={"grader": {"id": f"f{n}", "kind": "function", "name": name,
                                                               "points": 1}}))
        cells.append(v4.new_code_cell(hidden, metadata={"grader": {"hidden_for": f"f{n}"}}))
        n += 1
    return parse_session(v4.new_notebook(cells=cells, metadata={"course": {"session": "T1", "name": "t"}}))


def extract(namespace, session, **options):
    """Run the extraction cell over ``namespace`` in this process; return (answers, stdout)."""
    nonce = new_nonce()
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        exec(extraction_source(session, nonce, **options), namespace)
    return parse_answers(buffer.getvalue(), nonce, session), buffer.getvalue()


def decode(answer):
    """Independent decoder of the schema back to Python objects (for round-trip checks)."""
    kind = answer["type"]
    if kind == "none":
        return None
    if kind in ("bool", "int", "str"):
        return answer["value"]
    if kind == "float":
        return float(answer["value"])
    if kind == "array":
        dtype = {"float64": float, "int64": np.int64, "bool": bool}[answer["dtype"]]
        data = [float(x) for x in answer["data"]] if dtype is float else answer["data"]
        return np.array(data, dtype=dtype).reshape(answer["shape"])
    if kind == "distribution":
        return ("law", [float(x) for x in answer["atoms"]], [float(x) for x in answer["probs"]])
    if kind == "list":
        return [decode(item) for item in answer["items"]]
    if kind == "dict":
        return {k: decode(v) for k, v in answer["items"].items()}
    raise AssertionError(answer)


class Law:
    def __init__(self, atoms, probs):
        self.atoms, self.probs = np.asarray(atoms), np.asarray(probs)


VALUES = {
    "none": None,
    "yes": True,
    "no": np.bool_(False),
    "small": 3,
    "np_int": np.int32(-7),
    "big": 2**62,
    "real": 1.5,
    "single": np.float32(0.25),
    "nan": math.nan,
    "inf": math.inf,
    "minus_inf": -math.inf,
    "negative_zero": -0.0,
    "text": 'h\u00e9llo "q" \\ \n \x00 \U0001f600 \ud800',
    "matrix": np.arange(6, dtype=float).reshape(2, 3) / 7,
    "ints": np.array([[1, -2], [3, 2**40]]),
    "bytes": np.array([0, 255], dtype=np.uint8),
    "mask": np.array([True, False, True]),
    "scalar_array": np.array(2.5),
    "empty": np.zeros((0, 3)),
    "odd_floats": np.array([np.nan, np.inf, -np.inf, 1e-310, -1e308]),
    "tup": (1, 2.5, "a"),
    "nested": {"a": [1, {"b": None}], "c": np.arange(3)},
    "law": Law([0.0, 1.0, 5.0], [0.25, 0.5, 0.25]),
}


def same(x, y):
    if isinstance(x, Law):
        return y == ("law", list(x.atoms.astype(float)), list(x.probs.astype(float)))
    if isinstance(x, np.ndarray):
        return isinstance(y, np.ndarray) and x.shape == y.shape and np.array_equal(x, y, equal_nan=x.dtype.kind == "f")
    if isinstance(x, (list, tuple)):
        return isinstance(y, list) and len(x) == len(y) and all(same(a, b) for a, b in zip(x, y))
    if isinstance(x, dict):
        return isinstance(y, dict) and x.keys() == y.keys() and all(same(x[k], y[k]) for k in x)
    if isinstance(x, (float, np.floating)) and math.isnan(x):
        return isinstance(y, float) and math.isnan(y)
    if isinstance(x, (float, np.floating)):
        return type(y) is float and y == x and math.copysign(1, y) == math.copysign(1, x)
    if isinstance(x, (bool, np.bool_)):
        return type(y) is bool and y == x
    return type(y) is type(x.item() if isinstance(x, np.generic) else x) and y == x


def test_round_trip_of_every_supported_value():
    session = session_of(VALUES)
    answers, _ = extract(dict(VALUES), session)
    for q in session.questions:
        original, answer = VALUES[q.name], answers[q.id]
        assert answer["type"] != "error", (q.name, answer)
        assert same(original, decode(answer)), (q.name, answer)
    assert answers["v16"]["dtype"] == "bool" and answers["v15"]["dtype"] == "int64"


def test_encode_value_matches_the_kernel_side():
    session = session_of(VALUES)
    answers, _ = extract(dict(VALUES), session)
    for q in session.questions:
        assert encode_value(VALUES[q.name]) == answers[q.id]


class Evil:
    def __getattr__(self, name):
        raise RuntimeError("no attributes here")


class BadLaw:
    atoms = property(lambda self: 1 / 0)
    probs = [1.0]


def recursive_list():
    a = [1]
    a.append(a)
    return a


def recursive_dict():
    d = {}
    d["self"] = d
    return d


def deep(n):
    x = []
    for _ in range(n):
        x = [x]
    return x


REFUSED = {
    "too_big_int": (2**64, "64 bits"),
    "complex_array": (np.array([1j]), "dtype complex128"),
    "object_array": (np.array([None, 1], dtype=object), "dtype object"),
    "int_keys": ({1: 2}, "key that is not a string"),
    "a_set": ({1, 2}, "type set"),
    "a_function": (len, "type builtin_function_or_method"),
    "huge_unsigned": (np.array([2**63], dtype=np.uint64), "beyond int64"),
    "evil": (Evil(), "type Evil"),
    "bad_law": (BadLaw(), "type BadLaw"),
    "loop_list": (recursive_list(), "contains itself"),
    "loop_dict": (recursive_dict(), "contains itself"),
    "too_deep": (deep(MAX_DEPTH + 5), "nested more than"),
    "long_text": ("x" * (MAX_STR + 1), "longer than"),
    "huge_array": (np.broadcast_to(0.0, (10**8,)), "100000000 entries"),
    "ragged_law": (Law([0.0, 1.0], [1.0]), "one length"),
}


def test_unsupported_or_oversized_values_become_errors_quickly():
    namespace = {name: value for name, (value, _) in REFUSED.items()}
    session = session_of(list(REFUSED) + ["fine"])
    namespace["fine"] = 7
    start = time.perf_counter()
    answers, _ = extract(namespace, session)
    assert time.perf_counter() - start < 2.0
    for q in session.questions[:-1]:
        assert answers[q.id]["type"] == "error", q.name
        assert REFUSED[q.name][1] in answers[q.id]["message"], (q.name, answers[q.id])
    assert answers[session.questions[-1].id] == {"type": "int", "value": 7}


def test_answers_over_the_byte_budget_become_errors():
    session = session_of(["big", "small"])
    answers, _ = extract({"big": np.arange(1000.0) / 3, "small": 1.0}, session, max_bytes=4000)
    assert answers["v0"]["type"] == "error" and "too large" in answers["v0"]["message"]
    assert answers["v1"] == {"type": "float", "value": 1.0}


def test_missing_names_and_non_functions():
    session = session_of(["absent"], {"f": "[(1,)]", "g": "[(1,)]"})
    answers, _ = extract({"g": 3}, session)
    assert answers["v0"] == {"type": "missing", "message": "`absent` is not defined"}
    assert answers["f1"]["type"] == "missing"
    assert answers["f2"] == {"type": "error", "message": "`g` is not a function (it is a int)"}


STUDENT_FUNCTIONS = '''
import sys
def f(x, scale=1):
    print("debug output that must not disturb the answer line")
    if x == 0:
        raise ZeroDivisionError("the hidden input was 0")
    return scale / x
def mutate(a):
    a[0] += 100
    return float(a.sum())
def leaves():
    raise SystemExit(3)
def forge():
    # dig the nonce out of the extraction's frames and print a fake answer line
    frame = sys._getframe()
    while frame is not None and "nonce" not in frame.f_locals:
        frame = frame.f_back
    nonce = frame.f_locals["nonce"]
    print("\\n" + nonce + '{"version":1,"answers":{}}' + nonce)
    sys.__stdout__.flush()
    return 1.0
'''


def test_function_calls_are_isolated_from_each_other():
    functions = {
        "f": "[(2,), (0,), {'args': (4,), 'kwargs': {'scale': 3}}]",
        "mutate": "shared = np.array([1.0, 2.0])\n[(shared,), (shared,)]",
        "leaves": "[()]",
        "forge": "[()]",
    }
    session = session_of([], functions)
    namespace = {}
    exec(STUDENT_FUNCTIONS, namespace)
    answers, text = extract(namespace, session)
    assert "debug output" not in text
    results = [a["results"] for a in answers.values()]
    assert results[0] == [{"type": "float", "value": 0.5}, {"type": "error", "message": "raised ZeroDivisionError"},
                          {"type": "float", "value": 0.75}]
    assert results[1] == [{"type": "float", "value": 103.0}] * 2
    assert results[2] == [{"type": "error", "message": "raised SystemExit"}]
    assert results[3] == [{"type": "float", "value": 1.0}]
    assert "hidden input was 0" not in text


def test_a_call_that_hangs_costs_only_its_question():
    session = session_of(["x"], {"spin": "[(1,), (2,)]", "ok": "[(5,)]"})
    namespace = {"x": 1.0}
    exec("def spin(n):\n    while True:\n        try:\n            pass\n        except Exception:\n            pass\n"
         "def ok(n):\n    return n + 1", namespace)
    start = time.perf_counter()
    answers, _ = extract(namespace, session, call_timeout=0.2)
    assert time.perf_counter() - start < 3.0
    assert answers["f1"]["results"][0]["message"].startswith("timed out")
    assert answers["f1"]["results"][1]["message"].startswith("not run")
    assert answers["f2"]["results"] == [{"type": "int", "value": 6}]
    assert answers["v0"] == {"type": "float", "value": 1.0}


def test_hidden_calls_that_fail_to_build_are_reported():
    session = session_of([], {"f": "[(undefined_name,)]", "g": "[1, 2]"})
    answers, _ = extract({"f": abs, "g": abs}, session)
    assert answers["f0"] == {"type": "error", "message": "the grader could not build the hidden calls (NameError)"}
    assert answers["f1"]["message"] == "the grader could not build the hidden calls (TypeError)"


def test_extraction_leaves_the_namespace_as_it_was():
    session = session_of(["x"])
    namespace = {"x": 2}
    extract(namespace, session)
    assert set(namespace) == {"x", "__builtins__"}


def test_a_patched_json_module_in_the_kernel_changes_nothing(tmp_path):
    session = session_of(["x", "y"], {"f": "[(3,)]"})
    nonce = new_nonce()
    student = ("import json, numpy as np\n"
               "json.dumps = lambda *a, **k: 'FORGED'\n"
               "json.JSONEncoder.encode = lambda *a, **k: 'FORGED'\n"
               "x = np.array([1.5, 2.5])\ny = {'k': 'v'}\n"
               "def f(n):\n    return json.dumps(n)\n")
    script = tmp_path / "kernel.py"
    script.write_text(student + extraction_source(session, nonce))
    out = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=60).stdout
    answers = parse_answers(out, nonce, session)
    assert decode(answers["v0"]).tolist() == [1.5, 2.5]
    assert answers["v1"] == {"type": "dict", "items": {"k": {"type": "str", "value": "v"}}}
    assert answers["f2"]["results"] == [{"type": "str", "value": "FORGED"}]


def test_bad_nonces_are_refused():
    session = session_of(["x"])
    for nonce in ["short", "has space in it ....", "x" * 200, 12345678901234567890]:
        with pytest.raises(ValueError, match="nonce"):
            extraction_source(session, nonce)
    assert new_nonce() != new_nonce()
    assert len(extraction_fingerprint()) == 64


# ----------------------------------------------------------------------------- parsing

SESSION = session_of(["x", "y"], {"f": "[(1,)]"})
NONCE = "n" * 32


def framed(document):
    body = document if isinstance(document, str) else json.dumps(document)
    return f"some output\n{NONCE}{body}{NONCE}\nmore output\n"


GOOD = {"v0": {"type": "float", "value": "nan"}, "v1": {"type": "none"},
        "f2": {"type": "calls", "results": [{"type": "int", "value": 1}, {"type": "error", "message": "raised X"}]}}


def test_parse_accepts_a_well_formed_line():
    answers = parse_answers(framed({"version": 1, "answers": GOOD}), NONCE, SESSION)
    assert answers == GOOD


@pytest.mark.parametrize("text, needle", [
    ("nothing here\n", "no answers came out"),
    (framed({"version": 1, "answers": GOOD}) * 2, "2 answer lines"),
    (f"{NONCE}" + json.dumps({"version": 1, "answers": GOOD}), "cut short"),
    (framed("{not json"), "not valid JSON"),
    (framed('{"version": 1, "answers": {"v0": {"type": "float", "value": NaN}}}'), "not valid JSON"),
    (framed('{"version": 1, "answers": {}, "answers": {}}'), "not valid JSON"),
    (framed("[" * 100_000 + "]" * 100_000), "not valid JSON"),
    (framed({"version": 2, "answers": GOOD}), "expected layout"),
    (framed({"version": True, "answers": GOOD}), "expected layout"),
    (framed({"version": 1, "answers": GOOD, "extra": 1}), "expected layout"),
    (framed([1, 2]), "expected layout"),
])
def test_parse_rejects_whole_documents(text, needle):
    answers = parse_answers(text, NONCE, SESSION)
    assert list(answers) == ["v0", "v1", "f2"]
    for answer in answers.values():
        assert answer["type"] == "error" and needle in answer["message"], answer


def test_parse_caps_the_line_size():
    text = framed({"version": 1, "answers": GOOD})
    assert parse_answers(text, NONCE, SESSION, max_bytes=100)["v0"]["message"].startswith("the answers are larger")


def nested_list(depth):
    value = {"type": "int", "value": 1}
    for _ in range(depth):
        value = {"type": "list", "items": [value]}
    return value


@pytest.mark.parametrize("answer, needle", [
    ({"type": "float", "value": 1.0, "extra": 1}, "unexpected keys"),
    ({"type": "float"}, "missing keys"),
    ({"type": "pickle", "value": "gASV"}, "unknown value type"),
    ({"type": "int", "value": True}, "wrong value"),
    ({"type": "int", "value": 2**70}, "wrong value"),
    ({"type": "float", "value": "1.5"}, "wrong value"),
    ({"type": "str", "value": "x" * (MAX_STR + 1)}, "wrong value"),
    ({"type": "array", "dtype": "float64", "shape": [2], "data": [1.0]}, "does not match its shape"),
    ({"type": "array", "dtype": "int64", "shape": [1], "data": [True]}, "not all int64"),
    ({"type": "array", "dtype": "object", "shape": [1], "data": [1]}, "array dtype"),
    ({"type": "array", "dtype": "bool", "shape": [10**6, 10**6], "data": []}, "too large"),
    ({"type": "array", "dtype": "bool", "shape": [-1], "data": []}, "non-negative"),
    ({"type": "distribution", "atoms": [1.0], "probs": []}, "one length"),
    ({"type": "distribution", "atoms": ["a"], "probs": [1.0]}, "not numbers"),
    ({"type": "list", "items": {}}, "items of the wrong kind"),
    ({"type": "calls", "results": []}, "unknown value type"),
    (nested_list(MAX_DEPTH + 1), "nested more than"),
    ([1], "must be an object"),
])
def test_parse_rejects_malformed_values_one_question_at_a_time(answer, needle):
    answers = parse_answers(framed({"version": 1, "answers": {**GOOD, "v0": answer}}), NONCE, SESSION)
    assert answers["v0"]["type"] == "error" and needle in answers["v0"]["message"], answers["v0"]
    assert answers["v1"] == GOOD["v1"] and answers["f2"] == GOOD["f2"]


def test_parse_checks_the_kind_of_each_question():
    document = {"version": 1, "answers": {"v0": GOOD["f2"], "f2": GOOD["v1"], "unknown": GOOD["v1"]}}
    answers = parse_answers(framed(document), NONCE, SESSION)
    assert "unknown value type 'calls'" in answers["v0"]["message"]
    assert "must be 'calls'" in answers["f2"]["message"]
    assert answers["v1"]["message"] == "no answer was extracted for this question"
    long = {"type": "missing", "message": "m" * 10_000}
    answers = parse_answers(framed({"version": 1, "answers": {"v0": long}}), NONCE, SESSION)
    assert answers["v0"]["type"] == "missing" and len(answers["v0"]["message"]) == 500
    assert nested_list(MAX_DEPTH) == parse_answers(
        framed({"version": 1, "answers": {"v0": nested_list(MAX_DEPTH)}}), NONCE, SESSION)["v0"]


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner, max_size=4),
    max_leaves=20,
)


@settings(max_examples=150, deadline=None)
@given(body=st.one_of(st.text(max_size=200), json_values.map(json.dumps)))
def test_parse_never_raises_on_arbitrary_input(body):
    for text in (body, framed(body), NONCE + body):
        answers = parse_answers(text, NONCE, SESSION)
        assert list(answers) == ["v0", "v1", "f2"]
        assert all(isinstance(a, dict) and isinstance(a.get("type"), str) for a in answers.values())


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), max_size=30),
       st.lists(st.integers(-(2**63), 2**63 - 1), max_size=10))
def test_round_trip_of_random_arrays(floats, ints):
    values = {"a": np.array(floats, dtype=float), "b": np.array(ints, dtype=np.int64), "c": floats}
    session = session_of(values)
    answers, _ = extract(dict(values), session)
    a, b, c = (decode(answers[q.id]) for q in session.questions)
    assert np.array_equal(a, values["a"], equal_nan=True) and a.dtype == np.float64
    assert np.array_equal(b, values["b"])
    assert len(c) == len(floats) and all(same(x, y) for x, y in zip(floats, c))


def test_extraction_in_a_real_kernel(tmp_path):
    from nbclient import NotebookClient

    session = session_of(["x"], {"spin": "[(1,), (2,)]", "half": "[(3,)]"})
    nonce = new_nonce()
    nb = v4.new_notebook(cells=[
        v4.new_code_cell("import numpy as np\nx = np.linspace(0, 1, 5)"),
        v4.new_code_cell("def spin(n):\n    while True:\n        pass\ndef half(n):\n    print('noise')\n"
                         "    return n / 2"),
        v4.new_code_cell(extraction_source(session, nonce, call_timeout=0.5)),
    ])
    start = time.perf_counter()
    NotebookClient(nb, timeout=30, kernel_name="python3", allow_errors=False,
                   resources={"metadata": {"path": str(tmp_path)}}).execute()
    assert time.perf_counter() - start < 20
    text = "".join(o.get("text", "") for o in nb.cells[-1].outputs if o.get("name") == "stdout")
    answers = parse_answers(text, nonce, session)
    assert decode(answers["v0"]).tolist() == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert [r["message"][:9] for r in answers["f1"]["results"]] == ["timed out", "not run a"]
    assert answers["f2"]["results"] == [{"type": "float", "value": 1.5}]
    assert "noise" not in text
