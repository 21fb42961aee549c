"""The similarity report: planted copies rank first, the given code and the solution do not count.

The class is synthetic: the fixture session's four questions, each solved in one of five
genuinely different ways (different algorithms and structure, not only names), with
student-chosen names. The 25 independent students get the variant tuples
``(a, b, a + b, a + 2b) mod 5``: any two of them solved at most one question the same way
(a Reed-Solomon code of distance 3), as in a real class where a few students find the same
one-liner. Copies are planted on top: verbatim, renamed, reordered, commented, with other
literals, other whitespace, all of these at once, and one that no longer parses.
"""

from __future__ import annotations

import copy
import json
import random
import re
import time

import numpy as np
import pytest

from grader import authoring, similarity
from grading_support import SOURCE, filled, untouched, write

# --------------------------------------------------------------------------- the class

# Each variant is a template: {a}, {b}, {c}, {f} are names the student chooses.
Q1 = [
    "{a} = np.arange(1, 7)\nexpected_square = float(np.mean({a} ** 2))\nprint(expected_square)",
    "{a} = 0\nfor {b} in range(1, 7):\n    {a} += {b} * {b}\nexpected_square = {a} / 6\nprint(expected_square)",
    "expected_square = sum({b} ** 2 for {b} in [1, 2, 3, 4, 5, 6]) / len([1, 2, 3, 4, 5, 6])\n"
    "print(expected_square)",
    "{c} = 6\nexpected_square = ({c} + 1) * (2 * {c} + 1) / 6\nprint(expected_square)",
    "{a} = np.full(6, 1 / 6)\n{b} = np.arange(1, 7) ** 2\nexpected_square = float({a} @ {b})\n"
    "print(expected_square)",
]
Q2 = [
    "candidates = np.arange(100, 141)\n"
    "def {f}({a}):\n"
    "    for {b} in range(2, int({a} ** 0.5) + 1):\n"
    "        if {a} % {b} == 0:\n"
    "            return False\n"
    "    return True\n"
    "primes = np.array([{c} for {c} in candidates if {f}({c})])",
    "candidates = np.arange(100, 141)\n"
    "{a} = np.ones(141, dtype=bool)\n"
    "{a}[:2] = False\n"
    "for {b} in range(2, 12):\n"
    "    {a}[{b} * {b}::{b}] = False\n"
    "primes = candidates[{a}[candidates]]",
    "candidates = np.arange(100, 141)\n"
    "{a} = []\n"
    "for {c} in candidates:\n"
    "    if all({c} % {b} != 0 for {b} in range(2, {c})):\n"
    "        {a}.append({c})\n"
    "primes = np.array({a}, dtype=int)",
    "candidates = np.arange(100, 141)\n"
    "{a} = []\n"
    "{c} = 0\n"
    "while {c} < len(candidates):\n"
    "    {b} = 2\n"
    "    while {b} * {b} <= candidates[{c}] and candidates[{c}] % {b}:\n"
    "        {b} += 1\n"
    "    if {b} * {b} > candidates[{c}]:\n"
    "        {a}.append(int(candidates[{c}]))\n"
    "    {c} += 1\n"
    "primes = np.asarray({a})",
    "candidates = np.arange(100, 141)\n"
    "{b} = np.arange(2, 141)\n"
    "{a} = (candidates[:, None] % {b}[None, :] == 0) & ({b}[None, :] < candidates[:, None])\n"
    "primes = candidates[{a}.sum(axis=1) == 0]",
]
_Q3_HEAD = 'def softplus({a}):\n    """Return log(1 + exp(x)) elementwise."""\n'
Q3 = [
    _Q3_HEAD + "    {a} = np.asarray({a}, dtype=float)\n"
    "    return np.where({a} > 0, {a} + np.log1p(np.exp(-{a})), np.log1p(np.exp({a})))",
    _Q3_HEAD + "    return np.logaddexp(0.0, {a})",
    _Q3_HEAD + "    {b} = np.array({a}, dtype=float, ndmin=1)\n"
    "    {c} = np.empty_like({b})\n"
    "    {f} = {b} > 30\n"
    "    {c}[{f}] = {b}[{f}]\n"
    "    {c}[~{f}] = np.log(1 + np.exp({b}[~{f}]))\n"
    "    return {c} if np.ndim({a}) else {c}[0]",
    _Q3_HEAD + "    {b} = np.abs({a})\n"
    "    {c} = np.log1p(np.exp(-{b}))\n"
    "    return ({a} + {b}) / 2 + {c}",
    "import math\n"
    "def {f}({b}):\n"
    "    if {b} > 0:\n"
    "        return {b} + math.log1p(math.exp(-{b}))\n"
    "    return math.log1p(math.exp({b}))\n" + _Q3_HEAD
    + "    return np.vectorize({f}, otypes=[float])({a})",
]
_Q4_HEAD = ('def discounted_return({a}, {b}=1.0):\n'
            '    """Return sum_t gamma**t * rewards[t] for a 1-D sequence of rewards."""\n')
Q4 = [
    _Q4_HEAD + "    {c} = 0.0\n    {f} = 1.0\n    for {g} in {a}:\n        {c} += {f} * {g}\n"
    "        {f} *= {b}\n    return {c}",
    _Q4_HEAD + "    {c} = 0.0\n    for {g} in reversed(list({a})):\n        {c} = {g} + {b} * {c}\n"
    "    return float({c})",
    _Q4_HEAD + "    return float(sum({b} ** {f} * {g} for {f}, {g} in enumerate({a})))",
    _Q4_HEAD + "    if len({a}) == 0:\n        return 0.0\n"
    "    return float(np.polyval(np.asarray({a}, dtype=float)[::-1], {b}))",
    _Q4_HEAD + "    {c} = np.cumprod(np.r_[1.0, np.full(len({a}) - 1, {b})]) if len({a}) else np.zeros(0)\n"
    "    return float(({c} * np.asarray({a}, dtype=float)).sum())",
]
QUESTIONS = {"q1": Q1, "q2": Q2, "q3": Q3, "q4": Q4}
NAMES = ["x", "y", "z", "vals", "arr", "data", "acc", "total", "tmp", "res", "out", "n", "k", "i",
         "j", "item", "elem", "helper", "aux", "step", "w", "t", "r", "s", "mask", "big", "cur"]
# code of the students' own (not graded) cells: a few checks, each student differently
SCRATCH = [
    "print(expected_square, {a})",
    "{a} = softplus(np.linspace(-5, 5, 11))\nprint({a}.min(), {a}.max())",
    "assert abs(discounted_return([1.0, 1.0], 0.5) - 1.5) < 1e-9",
    "print(len(primes), primes[:3])",
    "import matplotlib.pyplot as plt\n{b} = np.linspace(-4, 4, 50)\nplt.plot({b}, softplus({b}))\nplt.show()",
]


def names_for(rng: random.Random) -> dict:
    chosen = rng.sample(NAMES, 6)
    return dict(zip("abcfgh", chosen))


def student_nb(choice: tuple, names: dict, scratch: list[int]) -> dict:
    """The student notebook with question ``qi`` solved by variant ``choice[i]``."""
    nb = untouched()
    for cell in nb["cells"]:
        qid = cell.get("metadata", {}).get("grader", {}).get("id")
        if qid in QUESTIONS:
            cell["source"] = QUESTIONS[qid][choice[int(qid[1]) - 1]].format(**names)
    for n in scratch:
        nb["cells"].append({"cell_type": "code", "id": f"scratch-{n}", "metadata": {},
                            "execution_count": None, "outputs": [],
                            "source": SCRATCH[n].format(**names)})
    return nb


def independent_class(seed: int = 7) -> dict:
    """25 independent students: any two solved at most one question the same way."""
    rng = random.Random(seed)
    students = {}
    for a in range(5):
        for b in range(5):
            choice = (a, b, (a + b) % 5, (a + 2 * b) % 5)
            students[f"s{a}{b}"] = student_nb(choice, names_for(rng),
                                              rng.sample(range(len(SCRATCH)), 2))
    return students


def code_sources(nb):
    return [c for c in nb["cells"] if c["cell_type"] == "code"]


def renamed(nb: dict, mapping: dict) -> dict:
    nb = copy.deepcopy(nb)
    pattern = re.compile(r"\b(" + "|".join(map(re.escape, mapping)) + r")\b")
    for cell in code_sources(nb):
        cell["source"] = pattern.sub(lambda m: mapping[m.group()], "".join(cell["source"]))
    return nb


def edited(nb: dict, change) -> dict:
    nb = copy.deepcopy(nb)
    for cell in code_sources(nb):
        cell["source"] = change("".join(cell["source"]))
    return nb


def reordered(nb: dict, seed: int) -> dict:
    nb = copy.deepcopy(nb)
    cells = nb["cells"]
    code = [i for i, c in enumerate(cells) if c["cell_type"] == "code"]
    shuffled = [cells[i] for i in code]
    random.Random(seed).shuffle(shuffled)
    for i, cell in zip(code, shuffled):
        cells[i] = cell
    nb["cells"] = cells[::-1]
    return nb


def commented(source: str) -> str:
    lines = [re.sub(r"\s+#.*$", "", line) for line in source.split("\n")]
    out = []
    for n, line in enumerate(lines):
        if n % 2 == 0 and line.strip():
            indent = line[: len(line) - len(line.lstrip())]
            out.append(f"{indent}# step {n}: careful here")
        out.append(line + ("  # my own idea" if line.strip() and n % 3 == 0 else ""))
    return "\n".join(out)


def new_literals(source: str) -> str:
    source = re.sub(r"\b(\d+)\.(\d+)\b", lambda m: f"{m.group(1)}.{m.group(2)}5", source)
    source = re.sub(r"(?<![\w.])(\d+)(?![\w.])", lambda m: str(int(m.group(1)) + 1), source)
    return source.replace('"""', "'''")


def new_whitespace(source: str) -> str:
    lines = []
    for line in source.split("\n"):
        stripped = line.lstrip(" ")
        depth = (len(line) - len(stripped)) // 4
        body = re.sub(r" ?(\*\*|//|[=+*<>%/!-]?=|[+*<>%-]) ?", r" \1 ", stripped).replace(",", " ,  ")
        lines.append("  " * depth + body.rstrip())
        lines.append("")
    return "\n".join(lines) + "\n\n"


def name_mapping(nb: dict) -> dict:
    """Every student-chosen name of ``nb`` (from NAMES) mapped to a new one."""
    text = "\n".join("".join(c["source"]) for c in code_sources(nb))
    used = sorted({n for n in NAMES if re.search(rf"\b{n}\b", text)})
    return {n: f"my_{n}_{i}" for i, n in enumerate(used)}


def planted(students: dict) -> dict:
    """Copies of some independent students, named ``copy-<how>`` (and what each copies)."""
    def broken(source):
        return source.replace("return", "return (", 1)  # an unclosed bracket: no longer parses

    everything = edited(reordered(renamed(students["s44"], name_mapping(students["s44"])), 3),
                        lambda s: new_whitespace(new_literals(commented(s))))
    everything["cells"] = [c for c in everything["cells"] if not c["id"].startswith("scratch")]
    return {
        "copy-verbatim": ("s00", copy.deepcopy(students["s00"])),
        "copy-renamed": ("s11", renamed(students["s11"], name_mapping(students["s11"])
                                        | {"softplus": "soft_plus", "discounted_return": "dr"})),
        "copy-reordered": ("s22", reordered(students["s22"], 1)),
        "copy-commented": ("s33", edited(students["s33"], commented)),
        "copy-literals": ("s40", edited(students["s40"], new_literals)),
        "copy-whitespace": ("s13", edited(students["s13"], new_whitespace)),
        "copy-everything": ("s44", everything),
        "copy-broken": ("s31", edited(students["s31"], broken)),
    }


def pasted_solution() -> dict:
    """The student notebook with each question cell replaced by the instructor's cell."""
    solution = {c["metadata"]["grader"]["id"]: c["source"] for c in filled()["cells"]
                if "id" in c.get("metadata", {}).get("grader", {})}
    nb = untouched()
    for cell in nb["cells"]:
        qid = cell.get("metadata", {}).get("grader", {}).get("id")
        if qid in solution:
            cell["source"] = solution[qid]
    return nb


@pytest.fixture(scope="module")
def session():
    return authoring.load_session(SOURCE)


@pytest.fixture(scope="module")
def classroom():
    students = independent_class()
    copies = planted(students)
    submissions = dict(students)
    submissions.update({name: nb for name, (_, nb) in copies.items()})
    submissions["starter-1"] = untouched()
    submissions["starter-2"] = untouched()
    submissions["pasted-solution-1"] = filled()
    submissions["pasted-solution-2"] = pasted_solution()
    return submissions, {name: source for name, (source, _) in copies.items()}


# --------------------------------------------------------------------------- fingerprints

def test_fingerprints_ignore_names_literals_comments_and_layout():
    original = ("def mean_square(values, weight=2):\n"
                '    """The weighted mean of the squares."""\n'
                "    total = 0\n"
                "    for v in values:\n"
                "        total += weight * v ** 2\n"
                "    return total / len(values)\n")
    disguised = ("def ms(xs,w=3.5):  # mine!\n"
                 "\n"
                 "  acc=0 ; \n"
                 "  for x in xs :\n"
                 "\n"
                 "      acc += w*x**7\n"
                 "  return (acc\n"
                 "          / len(xs))\n")
    a, b = similarity.fingerprints(original), similarity.fingerprints(disguised)
    assert a.size > 0 and a.dtype == np.uint64
    # the parentheses of the last line are new tokens: only the k-grams over them differ
    assert len(np.intersect1d(a, b)) >= 0.6 * a.size
    assert np.array_equal(similarity.fingerprints(original.replace("(values,", "(values ,")), a)
    different = ("def mean_square(values, weight=2):\n"
                 "    return sum(weight * v ** 2 for v in values) / len(values)\n")
    # only the k-grams of the shared header line (``def ... :`` and the block opening)
    assert len(np.intersect1d(a, similarity.fingerprints(different))) <= 0.2 * a.size


def tokenize_reference(source: str) -> tuple[list[str], list[int]]:
    """The normalization of the module docstring, done with the standard ``tokenize``."""
    import io
    import keyword
    import tokenize

    kinds, statement = [], []
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type in (tokenize.COMMENT, tokenize.NL, tokenize.ENCODING, tokenize.ENDMARKER):
            continue
        if tok.type == tokenize.NEWLINE or (tok.type == tokenize.OP and tok.string == ";"):
            if statement and all(t == ("S", None) for t in statement):
                statement = []  # a docstring
            if statement:
                kinds += statement + [("\u23ce", None)]
            statement = []
        elif tok.type in (tokenize.INDENT, tokenize.DEDENT):
            kinds += statement + [("\u21e5" if tok.type == tokenize.INDENT else "\u21e4", None)]
            statement = []
        elif tok.type == tokenize.NUMBER:
            statement.append(("N", None))
        elif tok.type == tokenize.STRING:
            if not statement or statement[-1] != ("S", None):
                statement.append(("S", None))
        elif tok.type == tokenize.NAME and not keyword.iskeyword(tok.string) and not (
                statement and statement[-1] == (".", None)):
            statement.append(("", tok.string))
        else:
            statement.append((tok.string, None))
    kinds += statement
    tokens, previous, last = [], [], {}
    for i, (text, name) in enumerate(kinds):
        tokens.append(text)
        previous.append(-1 if name is None else i - last.get(name, i))
        if name is not None:
            last[name] = i
    return tokens, previous


def test_the_lexer_agrees_with_tokenize_on_valid_code(session):
    sources = [v.format(**dict(zip("abcfgh", NAMES))) for q in QUESTIONS.values() for v in q]
    sources += similarity.template_sources(session) + [SCRATCH[1].format(a="a", b="b")]
    sources.append("x = (1 +\n     2); y = [a\n for a in 'ab' 'cd']\nif x:\n\tz = f'{x!r}' \\\n  + 'q'\n")
    for source in sources:
        assert similarity.normalized_tokens(source) == tokenize_reference(source), source


def test_renaming_keeps_the_data_flow():
    """``a = a + b`` and ``a = b + c`` are not the same code, whatever the names."""
    same = similarity.normalized_tokens("total = total + item * 2")
    assert same == similarity.normalized_tokens("s = s + x * 9")
    assert same != similarity.normalized_tokens("s = x + y * 9")


def test_code_that_does_not_parse_is_fingerprinted_anyway():
    good = "def f(x):\n    y = np.sqrt(x + 1.0)\n    return np.maximum(y, 0) * np.log(y + 2)\n"
    for bad in (good.replace("(x + 1.0)", "(x + 1.0"), good + "    return 'unterminated\n",
                good.replace("    return", "  return"), "%timeit f(3)\n!ls\n" + good, "\x00\x1b" + good):
        shared = np.intersect1d(similarity.fingerprints(good), similarity.fingerprints(bad))
        assert shared.size > 0, bad
    assert similarity.fingerprints("").size == 0
    assert similarity.fingerprints("x = 1").size == 0  # fewer than k tokens
    with pytest.raises(ValueError):
        similarity.fingerprints("x", k=0)


def test_fingerprints_are_stable_across_processes():
    import subprocess
    import sys

    code = "def f(a, b):\n    return [a * i + b for i in range(10) if i % 2]\n"
    here = similarity.fingerprints(code).tolist()
    there = subprocess.run(
        [sys.executable, "-c", "import sys; from grader.similarity import fingerprints; "
         "print(fingerprints(sys.stdin.read()).tolist())"],
        input=code, capture_output=True, text=True, check=True,
        env={"PYTHONHASHSEED": "123", "PATH": ""}).stdout
    assert json.loads(there) == here


# --------------------------------------------------------------------------- ranking

def test_planted_copies_rank_above_every_independent_pair(session, classroom):
    submissions, copied = classroom
    pairs = similarity.compare(session, submissions, top=None)
    planted_pairs = {tuple(sorted((c, s))) for c, s in copied.items()}
    ranked = [(p.first, p.second) for p in pairs]
    assert set(ranked[:len(planted_pairs)]) == planted_pairs, pairs[:len(planted_pairs) + 3]
    planted_scores = [p.score for p in pairs if (p.first, p.second) in planted_pairs]
    others = [p.score for p in pairs if (p.first, p.second) not in planted_pairs]
    print(f"\nplanted copies score {min(planted_scores):.2f} to {max(planted_scores):.2f}; "
          f"the best other pair {max(others, default=0):.2f}")
    assert min(planted_scores) >= 0.6
    verbatim = next(p for p in pairs if "copy-verbatim" in (p.first, p.second))
    assert verbatim.score == 1.0
    # its matched cells pair each question cell with its copy
    assert {(m.first, m.second) for m in verbatim.cells if m.score == 1.0} >= {
        (i, i) for i, c in enumerate(submissions["s00"]["cells"])
        if c.get("metadata", {}).get("grader", {}).get("id") in ("q2", "q3", "q4")}


def test_reordered_cells_are_matched_to_their_originals(session, classroom):
    submissions, _ = classroom
    pair = similarity.compare(session, {k: submissions[k] for k in ("s22", "copy-reordered")})[0]
    assert pair.score == 1.0 and len(pair.cells) >= 4  # the four question cells at least
    for match in pair.cells[:4]:
        first, second = (submissions[pair.first]["cells"][match.first],
                         submissions[pair.second]["cells"][match.second])
        assert first["source"] == second["source"] == match.first_source == match.second_source


def test_starter_code_and_the_solution_are_not_shared(session, classroom):
    submissions, _ = classroom
    pairs = similarity.compare(session, submissions, top=None)
    scores = {(p.first, p.second): p.score for p in pairs}
    assert scores.get(("starter-1", "starter-2"), 0.0) == 0.0
    assert scores.get(("pasted-solution-1", "pasted-solution-2"), 0.0) == 0.0
    for (a, b), score in scores.items():
        if {a, b} & {"starter-1", "starter-2", "pasted-solution-1", "pasted-solution-2"}:
            assert score < 0.3, (a, b, score)
    # the template holds the solution and the given code
    template = similarity.template_sources(session)
    assert any("np.log1p(np.exp(-np.abs(x)))" in s for s in template)
    assert any("NotImplementedError" in s for s in template)


def test_an_idiom_of_the_whole_class_does_not_count(session):
    idiom = ("def helper_sum(values):\n    acc = 0\n    for v in values:\n        acc += v * v\n"
             "    return acc\n")
    rng = random.Random(3)
    students = {}
    for n in range(12):
        names = names_for(rng)
        choice = (n % 5, (n + 1) % 5, (n + 3) % 5, (2 * n) % 5)
        nb = student_nb(choice, names, [])
        nb["cells"].append({"cell_type": "code", "id": "idiom", "metadata": {}, "outputs": [],
                            "execution_count": None, "source": idiom})
        students[f"t{n:02d}"] = nb
    with_idiom = similarity.compare(session, students, top=None, common=12)
    without = similarity.compare(session, students, top=None, common=11)
    assert max(p.shared for p in with_idiom) > max(p.shared for p in without)


# --------------------------------------------------------------------------- the page

def test_hostile_text_is_escaped(session, tmp_path):
    nb = untouched()
    for cell in nb["cells"]:
        if cell.get("metadata", {}).get("grader", {}).get("id") == "q3":
            cell["source"] = ('def softplus(x):\n    s = "</script><script>alert(1)</script>"\n'
                              "    \x1b[2J\u202e = np.logaddexp(0.0, x)  # <!-- \x00 -->\n"
                              "    return np.logaddexp(0.0, x) + 0 * len(s)\n")
    evil = "</script><script>alert('id')</script>\x1b]0;x\x07\u202e"
    pairs = similarity.compare(session, {evil: nb, "<b>bold</b>": copy.deepcopy(nb)})
    assert pairs and pairs[0].score > 0.5  # the whole cell (below min_size fingerprints)
    page = similarity.similarity_html(session, pairs, compared=2, skipped={"\x1b[31m<i>": "bad <json>"})
    assert "<script" not in page.lower() and "<b>" not in page and "<i>" not in page
    assert "&lt;/script&gt;&lt;script&gt;alert(1)&lt;/script&gt;" in page
    assert "&lt;!-- ? --&gt;" in page
    assert not re.search("[\x00-\x09\x0b-\x1f\x7f-\x9f\u202a-\u202e]", page)
    assert "Content-Security-Policy" in page


def test_report_reads_a_folder_and_writes_the_page(session, classroom, tmp_path):
    submissions, _ = classroom
    folder = tmp_path / "subs"
    folder.mkdir()
    for name in ("s00", "copy-verbatim", "s12", "starter-1"):
        write(folder, name, submissions[name])
    (folder / "broken.ipynb").write_text("{not json", encoding="utf-8")
    out = tmp_path / "out" / "similarity.html"
    pairs = similarity.report(session, folder, out, top=2)
    assert len(pairs) <= 2 and (pairs[0].first, pairs[0].second) == ("copy-verbatim", "s00")
    page = out.read_text(encoding="utf-8")
    assert "copy-verbatim" in page and "broken" in page and "not valid JSON" in page


def test_a_collected_folder_is_read_by_its_lms_ids(session, classroom, tmp_path):
    from grader import lms

    submissions, _ = classroom
    source = tmp_path / "class"
    source.mkdir()
    for name, student in (("José", "s00"), ("copy", "copy-verbatim")):
        (source / f"{name}.ipynb").write_text(json.dumps(submissions[student]), encoding="utf-8")
    lms.collect(source, tmp_path / "collected", roster=write_roster(tmp_path))
    notebooks, skipped = similarity.read_folder(session, tmp_path / "collected")
    assert sorted(notebooks) == ["José", "copy"]  # not the file key Jos~C3~A9
    assert list(skipped) == ["zed"] and "nothing submitted" in skipped["zed"]


def write_roster(folder):
    path = folder / "roster.csv"
    path.write_text("id,name\nJosé,José\ncopy,Copy\nzed,Zed\n", encoding="utf-8")
    return path


def test_main_similarity(tmp_path, classroom, capsys):
    submissions, _ = classroom
    folder = tmp_path / "subs"
    folder.mkdir()
    for name in ("s00", "copy-verbatim", "s34"):
        write(folder, name, submissions[name])
    out = tmp_path / "sim.html"
    solutions = str(SOURCE.parent)
    assert similarity.main_similarity(["H00", str(folder), "--out", str(out), "--top", "5",
                                       "--solutions", solutions]) == 0
    assert "copy-verbatim" in out.read_text(encoding="utf-8")
    assert "pair(s) shown" in capsys.readouterr().out
    assert similarity.main_similarity(["H99", str(folder), "--out", str(out), "--solutions", solutions]) == 2
    assert similarity.main_similarity(["H00", str(tmp_path / "none"), "--out", str(out),
                                       "--solutions", solutions]) == 2
    assert similarity.main_similarity(["H00", str(folder), "--out", str(out), "--top", "0",
                                       "--solutions", solutions]) == 2
    assert similarity.main_similarity(["H00", str(folder)]) == 2  # --out is required


# --------------------------------------------------------------------------- cost

def synthetic_class(count: int, cells: int, seed: int = 11) -> dict:
    """``count`` submissions of ``cells`` code cells each, random but plausible code."""
    rng = random.Random(seed)
    lines = ["{a} = np.zeros({n})", "{a} = [{b} * {n} for {b} in range({n})]", "{a} += {b}",
             "for {b} in range(len({a})):", "    {a}[{b}] = {a}[{b}] ** 2 - {n}",
             "print({a}, {b})", "{c} = np.mean({a}) + np.std({a})", "if {c} > {n}:",
             "    {c} = {c} / {n}", "{c} = sum({a}) / max(1, len({a}))", "{a} = np.cumsum({a})",
             "{b} = {a}.reshape(-1, 1) @ np.ones((1, {n}))", "{c} = softplus({a})",
             "{c} = discounted_return({a}, 0.{n})", "while {c} < {n}:", "    {c} += 1",
             "{a} = sorted({a}, reverse=True)", "{b} = dict(zip({a}, range({n})))",
             "assert len({a}) == {n}, 'size'", "{a} = np.clip({a}, -{n}, {n})"]
    students = independent_class(seed)
    base = list(students.values())
    out = {}
    for s in range(count):
        nb = copy.deepcopy(base[s % len(base)])
        while sum(c["cell_type"] == "code" for c in nb["cells"]) < cells:
            names = names_for(rng)
            body = []
            for _ in range(rng.randint(3, 8)):
                line = rng.choice(lines).format(n=rng.randint(2, 99), **names)
                body.append(line)
                if line.endswith(":"):
                    body.append("    " + rng.choice(lines[:4]).format(n=rng.randint(2, 9), **names))
            nb["cells"].append({"cell_type": "code", "id": f"x{len(nb['cells'])}", "metadata": {},
                                "outputs": [], "execution_count": None, "source": "\n".join(body)})
        out[f"student-{s:03d}"] = nb
    return out


def test_three_hundred_submissions_take_seconds(session):
    submissions = synthetic_class(300, 50)
    tokens = sum(len(similarity.normalized_tokens("".join(c["source"]))[0])
                 for nb in submissions.values() for c in code_sources(nb))
    start, cpu = time.perf_counter(), time.process_time()
    pairs = similarity.compare(session, submissions, top=50)
    seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
    print(f"\ncompared 300 submissions of 50 code cells ({tokens} tokens) in {seconds:.2f} s "
          f"({cpu:.2f} s of CPU time); best score {pairs[0].score:.2f}")
    assert len(pairs) == 50
    assert seconds < 60  # generous: about 2 s on a loaded 2-core machine


def test_pair_counts_agree_for_small_and_large_classes():
    """The dense count (small classes) and the sorting one (large classes) give the same pairs."""
    owner = np.array([0, 1, 2, 1, 2, 0, 3, 5, 1, 3, 5], dtype=np.int64)
    group_size = np.array([3, 2, 3, 1, 2])
    small = similarity._pair_counts(owner, group_size, 6)
    large = similarity._pair_counts(owner, group_size, 5_000)
    for got in (small, large):
        pairs = dict(zip(zip(got[0].tolist(), got[1].tolist()), zip(got[2].tolist(), got[3].tolist())))
        assert pairs == {(0, 1): (1, 0.5), (0, 2): (1, 0.5), (1, 2): (2, 1.5), (0, 3): (1, 0.5),
                         (0, 5): (1, 0.5), (3, 5): (2, 1.5)}
