"""Every student their own variant (grader/variants.py): codes, draws, notebooks, a class."""

from __future__ import annotations

import csv
import io
import json
import math

import pytest

from grader import assign, authoring, cli, variants
from grading_support import FIXTURE, LEVEL

SOURCE = FIXTURE / "solutions" / "shop.ipynb"
SPEC = {"count": {"range": [2, 30], "step": 1, "default": 4},
        "price": {"choices": [1.5, 2.0, 2.5, 3.0], "default": 2.0}}
SECRET = "ab" * 32


# --------------------------------------------------------------------------- codes and draws

def test_a_personal_code_needs_the_secret_and_the_id():
    code = variants.personal_code(SECRET, "12345")
    assert code == variants.personal_code(SECRET, "12345")                      # stable
    assert variants.normal_code(code) == code and len(code) == 11 and code[5] == "-"
    assert code != variants.personal_code(SECRET, "12346")                      # per student
    assert code != variants.personal_code("cd" * 32, "12345")                   # per secret
    assert variants.normal_code(code.lower().replace("-", " ")) == code         # forgiving
    assert variants.normal_code("ABC") is None and variants.normal_code(7) is None
    codes = {variants.personal_code(SECRET, str(k)) for k in range(2000)}
    assert len(codes) == 2000                                                   # no collision


def test_a_variant_is_drawn_from_its_rules_and_is_the_same_everywhere():
    seen = [variants.variant_of(variants.personal_code(SECRET, f"s{k}"), "H97", SPEC)
            for k in range(400)]
    assert all(v["count"] in range(2, 31) and v["price"] in (1.5, 2.0, 2.5, 3.0) for v in seen)
    counts = [v["count"] for v in seen]
    # 29 equally likely counts: each about 400/29 = 13.8 times; a chi-square bound at 1e-6
    expected = 400 / 29
    chi2 = sum((counts.count(c) - expected) ** 2 / expected for c in range(2, 31))
    assert chi2 < 80, chi2                                  # P(chi2_28 > 80) < 1e-6
    code = variants.personal_code(SECRET, "s1")
    assert variants.variant_of(code, "H97", SPEC) == seen[1]
    other_session = [variants.variant_of(variants.personal_code(SECRET, f"s{k}"), "H98", SPEC)
                     for k in range(400)]
    assert sum(a == b for a, b in zip(seen, other_session)) < 40   # per session: ties 1 in 116
    # each parameter has its own generator: a new parameter changes none of the others
    more = {**SPEC, "aardvark": {"range": [0.0, 1.0], "step": 0.125, "default": 0.5}}
    grown = variants.variant_of(code, "H97", more)
    assert {k: grown[k] for k in SPEC} == seen[1] and grown["aardvark"] in [k / 8 for k in range(9)]
    assert variants.variant_of(None, "H97", SPEC) == {"count": 4, "price": 2.0}


def test_a_float_range_gives_clean_grid_values():
    rule = {"x": {"range": [0.1, 0.7], "step": 0.1, "default": 0.3}}
    values = {variants.variant_of(variants.personal_code(SECRET, str(k)), "H", rule)["x"]
              for k in range(300)}
    assert values == {0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7}


def test_a_draw_rule_uses_its_generator():
    rule = {"seed": {"draw": "int(rng.integers(1, 10**6))", "default": 7}}
    a = variants.variant_of(variants.personal_code(SECRET, "a"), "H", rule)["seed"]
    b = variants.variant_of(variants.personal_code(SECRET, "b"), "H", rule)["seed"]
    assert isinstance(a, int) and 1 <= a < 10**6 and a != b


@pytest.mark.parametrize("spec, words", [
    ({}, "must map parameter names"),
    ({"1x": {"choices": [1], "default": 1}}, "short Python identifier"),
    ({"p": {"choices": [1, 2]}}, "needs a 'default'"),
    ({"p": {"choices": [1, 2], "default": 3}}, "not one of the choices"),
    ({"p": {"choices": [1], "range": [1, 2], "default": 1}}, "exactly one of"),
    ({"p": {"range": [1, 5], "default": 2}}, "a 'step' > 0"),
    ({"p": {"range": [5, 1], "step": 1, "default": 2}}, "low <= high"),
    ({"p": {"range": [1, 5], "step": 2, "default": 2}}, "not on the range's grid"),
    ({"p": {"draw": "rng.(", "default": 2}}, "does not parse"),
    ({"p": {"choices": [1], "default": 1, "seed": 3}}, "unknown keys ['seed']"),
])
def test_a_bad_rule_is_named(spec, words):
    with pytest.raises(ValueError) as error:
        variants.check_spec(spec)
    assert words in str(error.value)


def test_bind_finds_the_code_in_order(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv(variants.CODE_VARIABLE, raising=False)
    spec = json.dumps(SPEC)
    mine, other = variants.personal_code(SECRET, "me"), variants.personal_code(SECRET, "you")
    monkeypatch.setattr("builtins.input", lambda prompt: "")
    assert variants.bind("H97", spec) == (4, 2.0) and "No personal code" in capsys.readouterr().out
    monkeypatch.setattr("builtins.input", lambda prompt: mine.lower())
    expected = tuple(variants.variant_of(mine, "H97", SPEC).values())
    assert variants.bind("H97", spec) == expected                        # typed, then kept
    assert (tmp_path / variants.CODE_FILE).read_text().strip() == mine
    monkeypatch.setattr("builtins.input", lambda prompt: pytest.fail("asked twice"))
    assert variants.bind("H97", spec) == expected
    assert variants.bind("H97", spec, code=other) == tuple(
        variants.variant_of(other, "H97", SPEC).values())               # a personalized notebook
    monkeypatch.setenv(variants.CODE_VARIABLE, mine)
    assert variants.bind("H97", spec, code=other) == expected            # JupyterHub's first


# --------------------------------------------------------------------------- notebooks

def test_the_session_and_its_student_notebook():
    session = authoring.load_session(SOURCE)
    assert session.variants == SPEC
    student = assign.student_notebook(session)
    cell = next(c for c in student.cells if c.id == variants.CELL_ID)
    assert "bind('H97'" in cell.source and "code=" not in cell.source
    code = variants.personal_code(SECRET, "12345")
    personal = assign.student_notebook(session, code)
    assert f"code={code!r}" in next(c for c in personal.cells if c.id == variants.CELL_ID).source
    bound = variants.bind_notebook(session.notebook, {"count": 9, "price": 1.5})
    assert [c.source for c in bound.cells if variants.is_variant_cell(c)] == [
        "count, price = 9, 1.5  # the variant graded"]
    assert session.notebook.cells[2].source == "count, price = 4, 2.0"       # the source intact


@pytest.mark.parametrize("change, words", [
    (lambda nb: nb.cells.pop(2), "exactly one variant cell"),
    (lambda nb: nb.cells[2].metadata["grader"].update(extra=1), "exactly {'variant': true}"),
    (lambda nb: nb.metadata["course"].pop("variants"), "no course.variants"),
    (lambda nb: nb.metadata["course"]["variants"]["price"].pop("default"), "needs a 'default'"),
])
def test_a_bad_variant_source_is_named(change, words):
    import nbformat

    nb = nbformat.read(SOURCE, as_version=4)
    change(nb)
    with pytest.raises(ValueError) as error:
        authoring.parse_session(nb)
    assert words in str(error.value)


def test_personalized_notebooks_for_a_roster(tmp_path):
    (tmp_path / "secret").write_text(SECRET + "\n")
    (tmp_path / "roster.csv").write_text("id,name,email\n101,Ann,a@x.org\n102,Bo,b@x.org\n")
    assert cli.main(["assign", str(SOURCE), "--students", str(tmp_path / "roster.csv"),
                     "--secret", str(tmp_path / "secret"), "--out", str(tmp_path / "out")]) == 0
    for sid in ("101", "102"):
        text = (tmp_path / "out" / f"{sid}.ipynb").read_text()
        assert variants.personal_code(SECRET, sid) in text
    assert cli.main(["variants", "codes", str(tmp_path / "roster.csv"), "--secret",
                     str(tmp_path / "secret"), "--out", str(tmp_path / "codes.csv")]) == 0
    rows = list(csv.DictReader(io.StringIO((tmp_path / "codes.csv").read_text())))
    assert [(r["id"], r["code"]) for r in rows] == [
        (sid, variants.personal_code(SECRET, sid)) for sid in ("101", "102")]
    assert cli.main(["variants", "secret", "--out", str(tmp_path / "new")]) == 0
    assert len(variants.read_secret(tmp_path / "new")) == 64
    assert cli.main(["variants", "secret", "--out", str(tmp_path / "new")]) == 2   # never over one


def test_assign_check_runs_a_sample_of_variants(tmp_path):
    session = authoring.load_session(SOURCE)
    assert assign.check_variants(session, 2, cache_dir=tmp_path) == []
    same = authoring.parse_session(_with_variants(SOURCE, {"unused": {"choices": [1, 2],
                                                                      "default": 1}}))
    problems = assign.check_variants(same, 2, cache_dir=tmp_path)
    assert problems and "change nothing graded" in problems[-1]


def _with_variants(path, spec):
    import nbformat

    nb = nbformat.read(path, as_version=4)
    nb.metadata["course"]["variants"] = spec
    nb.cells[2].source = "unused = 1"
    nb.cells.insert(3, nbformat.v4.new_code_cell("count, price = 4, 2.0", id="fixed"))
    return nb


# --------------------------------------------------------------------------- a class

def _neighbour_notebook(values) -> dict:
    """The solution with the neighbour's numbers written in: what copying them gives."""
    nb = json.loads(SOURCE.read_text())
    for cell in nb["cells"]:
        grader = cell.get("metadata", {}).get("grader", {})
        if grader.get("id") == "q1":
            cell["source"] = f"bill = {values['count'] * values['price']!r}"
        elif grader.get("id") == "q2":
            cell["source"] = (f"prices = np.array({[k * values['price'] for k in range(values['count'])]!r})")
        elif grader.get("id") == "q3":
            cell["source"] = f"def cost(n):\n    return float(n * {values['price']!r})"
    return nb


def test_a_class_of_thirty_each_on_their_own_variant(tmp_path):
    (tmp_path / "secret").write_text(SECRET + "\n")
    ids = [f"s{k:02d}" for k in range(1, 31)]
    plan = {sid: variants.variant_of(variants.personal_code(SECRET, sid), "H97", SPEC) for sid in ids}
    cheat = "s30"
    victim = next(s for s in ids[:-1] if plan[s]["count"] != plan[cheat]["count"]
                  and plan[s]["price"] != plan[cheat]["price"])
    folder = tmp_path / "class"
    folder.mkdir()
    borrower, lender = "s29", "s28"         # hands in the notebook personalized for s28
    for sid in ids:
        nb = _neighbour_notebook(plan[victim]) if sid == cheat else json.loads(SOURCE.read_text())
        if sid == borrower:
            cell = next(c for c in nb["cells"] if variants.is_variant_cell(c))
            cell["source"] = variants.student_cell_source(
                "H97", SPEC, variants.personal_code(SECRET, lender))
        (folder / f"{sid}.ipynb").write_text(json.dumps(nb))
    cache = tmp_path / "cache"
    out = tmp_path / "out"
    from grader import batch

    session = authoring.load_session(SOURCE)
    rows = batch.grade_folder(session, folder, out, jobs=2, sandbox=LEVEL, cache_dir=cache,
                              progress=False, secret=SECRET, cell_timeout=30)
    by_id = {row["student"]: row for row in rows}
    assert all(by_id[sid]["total"] == 6 for sid in ids if sid != cheat), {
        s: r["total"] for s, r in by_id.items()}
    assert by_id[cheat]["total"] < 3                              # below half
    assert any(victim in flag for flag in by_id[cheat]["flags"]), by_id[cheat].get("flags")
    assert by_id[ids[0]]["variant"] == plan[ids[0]]
    # the borrowed notebook runs on its owner's own numbers, and says whose it was
    assert by_id[borrower]["total"] == 6 and f"personalized for student {lender}" in \
        by_id[borrower]["message"]
    assert not any("personalized" in by_id[s]["message"] for s in ids if s != borrower)
    # one reference run per distinct variant, no more
    distinct = {json.dumps(v, sort_keys=True) for v in plan.values()}
    assert len(list(cache.glob("reference-H97-*.json"))) == len(distinct)
    sheet = list(csv.DictReader(io.StringIO((out / "grades.csv").read_text())))
    assert [r["student"] for r in sheet if r["flags"]] == [cheat]
    feedback = (out / "feedback" / f"{ids[0]}.html").read_text()
    assert f"count = {plan[ids[0]]['count']}" in feedback
    assert math.isclose(float(next(r for r in sheet if r["student"] == ids[0])["total"]), 6)
