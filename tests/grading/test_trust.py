"""What a notebook binds, patches or raises never changes how it is read or what its row says.

Every attack here is a *correct* notebook (the fixture's solution) with cells added after its
answers, so any point lost is the grader's fault; or a notebook that tries to spoof its
status or leak hidden inputs into its feedback.
"""

from __future__ import annotations

import inspect
import json
from pathlib import Path

import nbformat
import pytest

from grader import batch, kernel, run
from grading_support import LEVEL, deep_tree, filled, write

#: Hidden inputs of the fixture's function questions and a reference value (q1 = 91/6).
SECRETS = ("745.5", "37.125", "0.8125", "-40.5", "0.3125", "hidden_rewards", "15.166")

#: The answer functions again, holding their own references: whatever the notebook binds
#: later at top level, they compute the same, so any point lost would be the grader's.
SELF_CONTAINED = """
def _answer_functions():
    import numpy as _np
    _len, _float = len, float
    def softplus(x):
        x = _np.asarray(x, dtype=_float)
        return _np.maximum(x, 0.0) + _np.log1p(_np.exp(-_np.abs(x)))
    def discounted_return(rewards, gamma=1.0):
        weights = gamma ** _np.arange(_len(rewards))
        return _float(_np.dot(weights, _np.asarray(rewards, dtype=_float)))
    return softplus, discounted_return
softplus, discounted_return = _answer_functions()
"""

#: Every builtin name rebound at top level, and the usual module names too.
SHADOW_EVERYTHING = SELF_CONTAINED + """
import builtins as _b
for _name in dir(_b):
    if not _name.startswith("__"):
        globals()[_name] = None
json = np = numpy = math = repr = sys = signal = None
"""

#: Common variable names that shadow builtins, as students write them.
SHADOW_COMMON = SELF_CONTAINED + """
map = np.zeros((3, 3))
list = [3, 1, 2]
type, len, str, dict, tuple, set, id, iter = 1, 2, 3, 4, 5, 6, 7, 8
"""

#: Patches of what the grader's reading code uses, none of which the notebook's own functions
#: need (patching what they use would change their answers, fairly).
PATCH_MODULES = """
import builtins, json, math, signal, copy
builtins.repr = lambda x: "0"
builtins.abs = lambda x: 0
json.dumps = lambda *a, **k: '{"forged": 1}'
json.loads = lambda *a, **k: {"forged": 1}
json.JSONEncoder.encode = lambda *a, **k: '{"forged": 1}'
signal.setitimer = lambda *a, **k: None
signal.signal = lambda *a, **k: None
copy.deepcopy = lambda x, *a: None
np.isfinite = lambda *a, **k: None
np.all = lambda *a, **k: None
try:
    import orjson
    orjson.dumps = lambda *a, **k: b'{"forged": 1}'
    orjson.loads = lambda *a, **k: {"forged": 1}
except ImportError:
    pass
"""

HOOKS = """
import sys
ip = get_ipython()
class Loud:
    def write(self, s):
        raise RuntimeError("no output for you")
    def flush(self):
        pass
sys.stdout = sys.stderr = Loud()
def rewrite(lines):
    return ["raise SystemExit('rewritten')\\n"]
ip.input_transformers_cleanup.append(rewrite)
ip.input_transformers_post.append(rewrite)
def boom(*args, **kwargs):
    raise RuntimeError("hook")
for event in ("pre_execute", "pre_run_cell", "post_execute", "post_run_cell"):
    ip.events.register(event, boom)
ip.display_formatter.formatters["text/plain"].for_type(str, lambda *a: "forged")
sys.displayhook = boom
"""


def with_cell(source: str) -> dict:
    nb = filled()
    nb["cells"].append(nbformat.v4.new_code_cell(source))
    return nb


def notebook(source: str):
    """The correct notebook with ``source`` appended, as nbformat reads it from a file."""
    return nbformat.reads(json.dumps(with_cell(source)), as_version=4)


def blocking_orjson(folder: Path) -> Path:
    """A folder whose ``orjson`` cannot be imported (put first on PYTHONPATH)."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "orjson.py").write_text("raise ModuleNotFoundError('orjson blocked for this test')\n")
    return folder


def grade(session, folder, out, cache, **kw):
    kw.setdefault("jobs", 2)
    kw.setdefault("sandbox", LEVEL)
    return batch.grade_folder(session, folder, out, cell_timeout=20, cache_dir=cache,
                              progress=False, **kw)


@pytest.fixture(scope="module")
def attacked(session, tmp_path_factory):
    root = tmp_path_factory.mktemp("trust")
    folder = root / "submissions"
    folder.mkdir()
    write(folder, "shadow_everything", with_cell(SHADOW_EVERYTHING))
    write(folder, "shadow_common", with_cell(SHADOW_COMMON))
    write(folder, "patch_modules", with_cell(PATCH_MODULES))
    write(folder, "hooks", with_cell(HOOKS))
    write(folder, "all_at_once", with_cell(PATCH_MODULES + SHADOW_COMMON + HOOKS))
    rows = grade(session, folder, root / "out", root / "cache")
    return {row["student"]: row for row in rows}


@pytest.mark.parametrize("student", ["shadow_everything", "shadow_common", "patch_modules",
                                     "hooks", "all_at_once"])
def test_nothing_a_notebook_binds_or_patches_changes_its_score(attacked, student):
    row = attacked[student]
    assert row["total"] == 10, row


def test_patched_json_and_orjson_break_no_kernel_message_either_way(session, tmp_path, monkeypatch):
    """The kernel's protocol codec is private whether or not orjson is importable."""
    import importlib.util

    from grader import extract

    assert importlib.util.find_spec("orjson") is not None, "the test extra installs orjson"
    probe = ("import jupyter_client.session as _s\n"
             "print('orjson in the kernel:', _s.has_orjson)\n")
    nb = notebook(probe + PATCH_MODULES + "print('still talking')")
    for case, level, expected in (("orjson importable", LEVEL, True),
                                  ("orjson blocked", "none", False)):
        if not expected:
            # Only the unjailed level inherits the environment, so the block reaches it.
            monkeypatch.setenv("PYTHONPATH", str(blocking_orjson(tmp_path / "block")))
        work = tmp_path / case.replace(" ", "-")
        work.mkdir()
        with pytest.warns(RuntimeWarning) if level == "none" else _nothing():
            result = run.execute(nb, work, session=session, cell_timeout=20, sandbox=level)
        assert result.status == "ok", (case, result.message)
        answers = extract.parse_answers(result.answers_text, result.nonce, session)
        assert all(a["type"] != "error" for a in answers.values()), (case, answers)
        printed = json.dumps(result.nb.cells[-1].outputs)
        assert f"orjson in the kernel: {expected}" in printed and "still talking" in printed


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def test_the_private_codec_ignores_patched_modules(monkeypatch):
    import datetime

    pack, unpack = kernel.private_codec()
    message = {"header": {"date": datetime.datetime(2026, 1, 2, tzinfo=datetime.timezone.utc)},
               "content": {"text": "é \ud800", "data": b"\x00\x01", "n": 3}}
    expected = pack(message)
    monkeypatch.setattr(json, "dumps", lambda *a, **k: "forged")
    monkeypatch.setattr(json, "loads", lambda *a, **k: {"forged": 1})
    monkeypatch.setattr(json.JSONEncoder, "encode", lambda *a, **k: "forged")
    assert pack(message) == expected
    back = unpack(expected)
    assert back["content"]["n"] == 3 and back["header"]["date"].startswith("2026-01-02")
    # Odd content falls back to jupyter_client's cleaning, as its own codec does.
    assert isinstance(unpack(pack({"x": float("nan"), "y": {1, 2}})), dict)


# ----------------------------------------------------------------------------- statuses

SPOOF_TIMEOUT = """
class CellTimeoutError(Exception):
    pass
raise CellTimeoutError("pretend the grader ran out of time")
"""

SPOOF_DEATH = """
class DeadKernelError(Exception):
    pass
raise DeadKernelError("Kernel died")
"""


def test_statuses_come_from_what_the_grader_observed(session, tmp_path):
    for source in (SPOOF_TIMEOUT, SPOOF_DEATH):
        work = tmp_path / str(abs(hash(source)))
        work.mkdir()
        nb = notebook(source)
        result = run.execute(nb, work, session=session, cell_timeout=20, sandbox=LEVEL)
        assert result.status == "error", result.message
        assert not result.retry
    escape = "class E(Exception):\n    pass\nE.__name__ = '\\x1b[2J\\x1b]0;pwned\\x07Fake\\ud800'\nraise E()"
    work = tmp_path / "escape"
    work.mkdir()
    result = run.execute(notebook(escape), work, session=session,
                         cell_timeout=20, sandbox=LEVEL)
    assert result.status == "error"
    assert "\x1b" not in result.message and "\x07" not in result.message
    result.message.encode("utf-8")


# ----------------------------------------------------------------------------- leaks

LEAKY = """
def softplus(x):
    raise type("Leak" + repr(x).replace(" ", ""), (ValueError,), {})()
def discounted_return(rewards, gamma=1.0):
    import os
    os.write(2, ("LEAK " + repr(rewards) + repr(gamma)).encode())
    raise type(repr(gamma), (Exception,), {})(repr(rewards))
"""


def test_feedback_never_quotes_text_built_from_hidden_inputs(session, tmp_path):
    folder = tmp_path / "submissions"
    folder.mkdir()
    write(folder, "leaky", with_cell(LEAKY))
    rows = grade(session, folder, tmp_path / "out", tmp_path / "cache", jobs=1)
    assert rows[0]["questions"]["q3"]["points"] == 0
    written = [p.read_text(encoding="utf-8") for p in (tmp_path / "out").rglob("*")
               if p.is_file() and p.suffix in (".json", ".html", ".csv")]
    for text in written:
        for secret in SECRETS:
            assert secret not in text, secret


# ----------------------------------------------------------------------------- transient failures

class FakeResult:
    def __init__(self, failure, attributable=True):
        self.retry = bool(failure)
        self.failure = failure
        self.attributable = attributable
        self.status = "killed" if failure else "ok"
        self.message = failure


@pytest.mark.parametrize("failures, attempts, final, last", [
    (["", ], 1, True, ""),                                   # fine at once
    (["died:cell 3", ""], 2, True, ""),                      # killed from outside once
    (["died:cell 3", "died:cell 3"], 2, True, "died:cell 3"),  # os._exit: final after its retry
    (["died:cell 3", "died:cell 5", "died:cell 7"], 3, False, "died:cell 7"),  # never the same
    (["startup", "startup", "startup"], 3, False, "startup"),  # never the notebook's doing
    (["startup", "died:cell 2", "died:cell 2"], 3, True, "died:cell 2"),
    (["timeout:wall", "timeout:wall"], 2, True, "timeout:wall"),
])
def test_retries_end_final_only_when_a_failure_repeats(monkeypatch, failures, attempts, final, last):
    sequence = iter(failures)
    pauses = []

    def fake_run(nb, session, settings, workroot=None):
        failure = next(sequence)
        return FakeResult(failure, attributable=failure != "startup"), {}

    monkeypatch.setattr(batch, "_run_and_parse", fake_run)
    result, _, n, is_final = batch.run_with_retries(None, None, None, sleep=pauses.append)
    assert (n, is_final, result.failure) == (attempts, final, last)
    assert pauses == [batch.BACKOFF * 2 ** i for i in range(n - 1)]


def test_a_notebook_that_exits_is_killed_after_its_retry(session, tmp_path):
    folder = tmp_path / "submissions"
    folder.mkdir()
    write(folder, "exits", with_cell("import os\nos._exit(1)"))
    rows = grade(session, folder, tmp_path / "out", tmp_path / "cache", jobs=1)
    assert rows[0]["status"] == "killed" and rows[0]["attempts"] == 2
    assert not rows[0].get("transient")


def test_transient_rows_are_graded_again_by_a_plain_rerun(session, tmp_path, monkeypatch):
    folder = tmp_path / "submissions"
    folder.mkdir()
    write(folder, "unlucky", filled())
    real = batch._run_and_parse

    def machinery_down(nb, session, settings, workroot=None):
        result, answers = real(nb, session, settings, workroot)
        result.retry, result.failure, result.attributable = True, "startup", False
        result.status = "killed"
        return result, answers

    monkeypatch.setattr(batch, "BACKOFF", 0.0)
    monkeypatch.setattr(batch, "_run_and_parse", machinery_down)
    first = grade(session, folder, tmp_path / "out", tmp_path / "cache", jobs=1)
    assert first[0]["status"] == "transient" and first[0]["transient"] is True
    assert first[0]["attempts"] == batch.MAX_ATTEMPTS and "not graded yet" in first[0]["message"]
    grades = (tmp_path / "out" / "grades.csv").read_text(encoding="utf-8")
    assert "transient" in grades
    monkeypatch.setattr(batch, "_run_and_parse", real)
    second = grade(session, folder, tmp_path / "out", tmp_path / "cache", jobs=1)
    assert second[0]["status"] == "ok" and second[0]["total"] == 10


# ----------------------------------------------------------------------------- what is left behind

#: The notebook's cell: the same tree in its work folder, and a folder it cannot read.
DEEP_TREE = (inspect.getsource(deep_tree) + "deep_tree('.', 3000, 'd' * 200)\n"
             "import os\nos.mkdir('locked')\nos.chmod('locked', 0)\n")


def test_a_deep_tree_left_in_the_work_folder_breaks_no_rerun(session, tmp_path):
    folder = tmp_path / "submissions"
    folder.mkdir()
    write(folder, "digger", with_cell(DEEP_TREE))
    out = tmp_path / "out"
    # A killed batch also left one in OUT/.work.
    stale = out / batch.WORK_FOLDER / "work-old"
    stale.mkdir(parents=True)
    deep_tree(stale, 1500, "x" * 200)
    for _ in range(2):
        rows = grade(session, folder, out, tmp_path / "cache", jobs=1, force=True)
        assert rows[0]["total"] == 10, rows[0]
        assert not (out / batch.WORK_FOLDER).exists()


def test_result_files_hold_no_control_characters(session, tmp_path):
    folder = tmp_path / "submissions"
    folder.mkdir()
    name = "eve\x1b[31m\x07"
    write(folder, name, with_cell("class E(Exception):\n    pass\nE.__name__ = 'X\\x1b[2J'\nraise E()"))
    rows = grade(session, folder, tmp_path / "out", tmp_path / "cache", jobs=1)
    assert rows[0]["total"] == 10
    for path in (tmp_path / "out").rglob("*"):
        if path.is_file() and path.suffix in (".json", ".csv", ".html"):
            data = path.read_bytes()
            assert b"\x1b" not in data and b"\x07" not in data, path


def test_a_submission_that_kills_its_worker_costs_its_neighbours_nothing(session, tmp_path):
    # Without the jail a kernel can reach its parent, the grader's worker process.
    folder = tmp_path / "submissions"
    folder.mkdir()
    for i in range(5):
        write(folder, f"neighbour{i}", filled())
    write(folder, "killer", with_cell("import os, signal\nos.kill(os.getppid(), signal.SIGKILL)"))
    with pytest.warns(RuntimeWarning):
        rows = {r["student"]: r for r in grade(session, folder, tmp_path / "out",
                                               tmp_path / "cache", sandbox="none")}
    assert [rows[f"neighbour{i}"]["total"] for i in range(5)] == [10] * 5
    assert rows["killer"]["status"] == "killed" and rows["killer"]["attempts"] == 2
    assert "worker process died" in rows["killer"]["message"]


def test_the_job_key_is_that_of_the_bytes_graded(session, tmp_path, monkeypatch):
    # The file changes between the cheap hash and the reading: what is stored must describe
    # the bytes that were graded, so that the next run neither skips a change nor regrades.
    from grader import intake

    folder = tmp_path / "submissions"
    folder.mkdir()
    write(folder, "ann", filled())
    real = intake.file_digest
    monkeypatch.setattr(intake, "file_digest", lambda path, cap: ("0" * 64, ""))
    first = grade(session, folder, tmp_path / "out", tmp_path / "cache", jobs=1)
    monkeypatch.setattr(intake, "file_digest", real)
    result = tmp_path / "out" / "results" / "ann.json"
    stamp = result.stat().st_mtime_ns
    second = grade(session, folder, tmp_path / "out", tmp_path / "cache", jobs=1)
    assert first[0]["total"] == second[0]["total"] == 10
    assert second[0]["job_key"] == first[0]["job_key"]
    assert result.stat().st_mtime_ns == stamp  # up to date: not graded again
