"""Grade a folder of submissions: in parallel, resumably, one result file per student.

For each submission the pipeline is: read it (:mod:`grader.intake`), execute it in a fresh
jailed kernel with the extraction cell appended (:func:`grader.run.execute`), parse the
answers (:func:`grader.extract.parse_answers`) and score each question against the
reference answers (:func:`grader.compare.score`). Parsing and scoring happen in the
grader's process, never in the kernel.

The reference answers come from the solution notebook run through the very same path. They
are cached under ``cache_dir`` (by default ``.grader-cache/`` next to the ``solutions/``
folder, which no jailed kernel can see), keyed by the hash of the source, of the grader's
extraction code and of the run settings.

Resuming: ``OUT/results/<student>.json`` is written atomically (temporary file, then
``os.replace``) as soon as a submission is graded. It records a *job key*: the hash of the
submission's bytes, of the reference key and of the settings. A rerun skips every submission
whose result has the current key (unless ``force``), so a batch killed at any moment and
rerun ends with the same results, hence the same ``grades.csv``.

Where the submissions run: in a pool of local processes (``jobs``), or on the workers of an
existing Dask cluster (``scheduler``, see :mod:`grader.cluster`). Both paths compute each row
with :func:`compute_row` and write it with :func:`write_row` in the grading process, so the
job keys, result files and reports do not depend on where a submission ran: a batch started
on a cluster can be resumed locally, and the other way round.

Failures that may not be the submission's: a run whose kernel never answered, died (the OOM
killer, an operator, a dying worker machine, or a limit the notebook hit) or ran out of time
is tried again, up to :data:`MAX_ATTEMPTS` runs with a growing pause (:data:`BACKOFF`
seconds, doubled each time). A failure is final only when two runs in a row fail the same
way (same kind, same cell) after the notebook's own cells started: a notebook that calls
``os._exit`` or exceeds its memory limit is ``killed`` after its retry. Otherwise, when the
attempts run out, the row gets the status ``"transient"``, every question at 0 and a message
saying it is not a grade. Every row records its ``attempts``.

A row marked ``"transient": true`` (status ``"transient"``, or a failure of the grading
machinery: a worker without a working sandbox, a worker running another version of the kit,
the grader failing on this submission) is graded again by the next plain rerun.

Nothing a submission holds stops the batch: intake never raises (:mod:`grader.intake`), a
failure while grading one submission becomes that submission's row, every string of a row
is cleaned of control characters before it is written (:func:`grader.text.clean_tree`), and
work folders are removed whatever a notebook left in them (:func:`grader.files.remove_tree`).
"""

from __future__ import annotations

import concurrent.futures as futures
import contextlib
import dataclasses
import hashlib
import json
import multiprocessing
import os
import tempfile
import time
from pathlib import Path

from grader import intake, late, manual, report, variants
from grader import sandbox as jail_module
from grader.files import remove_tree
from grader.text import clean_tree

#: Version of the result-file layout (part of every job key).
RESULT_SCHEMA = 2
#: Runs of one submission at most, when runs fail in ways that may not be its own.
MAX_ATTEMPTS = 3
#: Seconds of pause before the second run (doubled before each further one).
BACKOFF = 1.0
#: Folder of OUT holding the kernels' work folders while a batch runs (emptied at start and end).
WORK_FOLDER = ".work"


class GradingError(RuntimeError):
    """The grader itself cannot go on (e.g. the solution notebook does not answer)."""


@dataclasses.dataclass(frozen=True)
class Settings:
    """How every submission of a batch is run.

    Attributes
    ----------
    cell_timeout : float
        Seconds per cell.
    wall_timeout : float or None
        Seconds per notebook (default of :func:`grader.run.execute` when None).
    limits : grader.sandbox.Limits
        Resource limits of each kernel.
    isolation : str
        Resolved isolation level, ``"bwrap"`` or ``"none"``.
    max_bytes : int
        Size cap of a submission file.
    """

    cell_timeout: float = 60
    wall_timeout: float | None = None
    limits: jail_module.Limits = jail_module.Limits()
    isolation: str = "bwrap"
    max_bytes: int = intake.MAX_BYTES

    def fingerprint(self) -> str:
        """Hash of everything here that can change a grade."""
        data = json.dumps([self.cell_timeout, self.wall_timeout, dataclasses.asdict(self.limits),
                           self.isolation, self.max_bytes], sort_keys=True)
        return hashlib.sha256(data.encode()).hexdigest()

    def to_dict(self) -> dict:
        """The settings as plain JSON data (the inverse of :meth:`from_dict`)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict) -> "Settings":
        """Rebuild settings from :meth:`to_dict`'s output (``ValueError`` if malformed)."""
        names = {f.name for f in dataclasses.fields(cls)}
        if not isinstance(data, dict) or set(data) != names or not isinstance(data["limits"], dict):
            raise ValueError(f"settings must be a dict with the keys {sorted(names)}")
        try:
            limits = jail_module.Limits(**data["limits"])
        except TypeError as exc:
            raise ValueError(f"malformed limits in the settings ({exc})") from None
        return cls(**{**data, "limits": limits})


def _digest(*parts) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


def write_json_atomically(path: Path, data) -> None:
    """Write ``data`` as JSON to ``path`` atomically (see :func:`grader.report.write_atomically`)."""
    report.write_atomically(path, json.dumps(data, indent=1, sort_keys=True, ensure_ascii=False))


def _read_json(path: Path):
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


# --------------------------------------------------------------------------- one run

def _run_and_parse(nb, session, settings: Settings, workroot=None):
    """Execute ``nb`` with the extraction cell in a fresh folder; return (RunResult, answers)."""
    from grader import extract, run

    if workroot is not None:
        Path(workroot).mkdir(parents=True, exist_ok=True)
    workdir = tempfile.mkdtemp(prefix="work-", dir=workroot)
    try:
        result = run.execute(nb, workdir, session=session, cell_timeout=settings.cell_timeout,
                             wall_timeout=settings.wall_timeout, limits=settings.limits,
                             sandbox=settings.isolation)
    finally:
        _remove_quietly(workdir)
    answers = extract.parse_answers(result.answers_text, result.nonce, session)
    return result, answers


def _remove_quietly(path) -> None:
    try:
        remove_tree(path)
    except OSError:
        pass


def run_with_retries(nb, session, settings: Settings, workroot=None, sleep=time.sleep):
    """Run ``nb`` until its outcome is trustworthy; return ``(RunResult, answers, attempts, final)``.

    A run that failed in a way that may not be the notebook's (``RunResult.retry``) is run
    again after a pause, up to :data:`MAX_ATTEMPTS` runs. ``final`` is True when the last
    result stands: it did not ask for a retry, or it repeated the previous run's failure
    after the notebook's cells had started. Otherwise the attempts ran out and the outcome
    is transient.
    """
    previous = None
    for attempt in range(1, MAX_ATTEMPTS + 1):
        result, answers = _run_and_parse(nb, session, settings, workroot)
        if not result.retry:
            return result, answers, attempt, True
        if result.attributable and result.failure == previous:
            return result, answers, attempt, True
        previous = result.failure if result.attributable else None
        if attempt < MAX_ATTEMPTS:
            sleep(BACKOFF * 2 ** (attempt - 1))
    return result, answers, MAX_ATTEMPTS, False


def default_cache_dir(session) -> Path:
    """``.grader-cache/`` next to the folder holding the session source."""
    if session.path is None:
        raise ValueError("the session was not read from a file: give cache_dir explicitly")
    return Path(session.path).resolve().parent.parent / ".grader-cache"


def library_fingerprint() -> str:
    """Hash of the ``course`` library's sources: the reference answers are computed with it.

    A change of the library (a new random stream, a fixed bug) changes the key, so cached
    reference answers are recomputed rather than silently reused.
    """
    import course

    return sources_fingerprint(course)


def sources_fingerprint(package) -> str:
    """SHA-256 (hex) of the names and bytes of every ``.py`` file of an imported package."""
    digest = hashlib.sha256()
    root = Path(package.__file__).resolve().parent
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


def reference_answers(session, settings: Settings, cache_dir=None, workroot=None,
                      variant: dict | None = None) -> tuple[dict, str]:
    """The reference answers of ``session`` and their key, computed once and cached.

    The solution notebook runs like any submission (``workroot``: where its work folder is
    made, default the temporary folder); with ``variant`` (parameter values, see
    :mod:`grader.variants`), on those values: each variant has its own answers and key.

    Raises
    ------
    GradingError
        If the solution notebook leaves a question unanswered, or fails to score full
        marks against itself.
    """
    from grader import compare, extract

    key = _digest(RESULT_SCHEMA, session.source_hash, extract.extraction_fingerprint(),
                  settings.fingerprint(), library_fingerprint(),
                  "" if variant is None else json.dumps(variant, sort_keys=True))
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir(session)
    path = cache / f"reference-{session.session_id}-{key[:24]}.json"
    cached = _read_json(path)
    if isinstance(cached, dict) and cached.get("key") == key:
        return cached["answers"], key
    notebook = session.notebook if variant is None else variants.bind_notebook(session.notebook,
                                                                               variant)
    result, answers, _, _ = run_with_retries(notebook, session, settings, workroot)
    broken = [f"{qid} ({a.get('message', '')})" for qid, a in answers.items()
              if a.get("type") in ("missing", "error")]
    if broken:
        detail = f" (run: {result.status}, {result.message})" if result.status != "ok" else ""
        raise GradingError(f"the solution notebook of {session.session_id} does not answer "
                           f"{'; '.join(broken)}{detail}"
                           + ("" if variant is None else f" in the variant {variant}"))
    for question in session.automatic_questions:
        points, message = compare.score(question, answers[question.id], answers[question.id])
        if points != question.points:
            raise GradingError(f"the solution of {question.id} does not match itself ({message})")
    cache.mkdir(parents=True, exist_ok=True)
    write_json_atomically(path, {"key": key, "session": session.session_id, "answers": answers})
    return answers, key


def _blank_questions(session, message: str) -> dict:
    return {q.id: {"points": 0.0, "max": q.points, "message": message} for q in session.questions}


#: Keys of every result row (a row may also hold ``"transient": true``, the ``"answers"`` to
#: the manual questions (:mod:`grader.manual`) and what :mod:`grader.late` adds).
ROW_KEYS = frozenset({"schema", "student", "session", "job_key", "status", "message",
                      "isolation", "questions", "total", "max", "seconds", "attempts"})


def result_row(session, student: str, job_key: str, status: str, message: str, isolation: str,
               questions: dict, seconds: float = 0.0, attempts: int = 1) -> dict:
    """The result row of one submission, from its scores by question id (see :data:`ROW_KEYS`)."""
    return {"schema": RESULT_SCHEMA, "student": student, "session": session.session_id,
            "job_key": job_key, "status": status, "message": message, "isolation": isolation,
            "questions": questions,
            "total": round(sum(q["points"] for q in questions.values()), 6),
            "max": session.max_points, "seconds": round(seconds, 3), "attempts": int(attempts)}


def ungraded_row(session, student: str, job_key: str, status: str, message: str,
                 isolation: str, *, transient: bool = False, attempts: int = 1) -> dict:
    """The result row of a submission that could not be graded (every question at 0).

    ``transient`` marks a failure of the grading machinery, not of the submission: a rerun
    grades such a submission again instead of keeping the row.
    """
    row = result_row(session, student, job_key, status, message, isolation,
                     _blank_questions(session, "not graded"), attempts=attempts)
    if transient:
        row["transient"] = True
    return row


def ungraded_task_row(task, status: str, message: str, *, transient: bool = False,
                      attempts: int = 1) -> dict:
    """:func:`ungraded_row` for a task of the batch (a tuple as in :func:`grade_one`)."""
    student, _, _, _, job_key, session, _, settings, _ = task
    return ungraded_row(session, student, job_key, status, message, settings.isolation,
                        transient=transient, attempts=attempts)


def compute_row(student: str, nb, note: str, job_key: str, session, reference: dict,
                settings: Settings, workroot=None) -> dict:
    """Run one readable submission and score it: its result row (nothing is written).

    Parameters
    ----------
    student : str
        The student id recorded in the row.
    nb : nbformat.NotebookNode
        The submission, as read by :func:`grader.intake.read_submission`.
    note : str
        The intake's note, put first in the row's message.
    job_key : str
        The submission's job key (see the module docstring).
    session : grader.authoring.Session
    reference : dict
        The reference answers, by question id (:func:`reference_answers`).
    settings : Settings
    workroot : path-like, optional
        Where the kernel's temporary work folder is made (default the temporary folder).

    Returns
    -------
    dict
        The result row. A failure of the grader on this submission gives an ``"error"`` row
        rather than an exception: one submission must never stop the batch.
    """
    from grader import compare

    try:
        result, answers, attempts, final = run_with_retries(nb, session, settings, workroot)
        if not final:
            return ungraded_row(session, student, job_key, "transient",
                                f"not graded yet: {attempts} runs failed in ways that may not "
                                f"be the notebook's doing (last: {result.message}); rerun the "
                                "same command to grade it", result.isolation, transient=True,
                                attempts=attempts)
        questions = {}
        for question in session.questions:
            if question.automatic:
                points, message = compare.score(question, answers[question.id],
                                                reference[question.id])
            else:
                points, message = 0.0, manual.PENDING
            questions[question.id] = {"points": float(points), "max": question.points,
                                      "message": message}
        message = "; ".join(filter(None, [note, result.message]))
        row = result_row(session, student, job_key, result.status, message,
                         result.isolation, questions, result.seconds, attempts)
        if session.manual_questions:
            row["answers"] = manual.answers_of(result.nb, session)
        flags = _other_variants(session, questions, answers, reference.get(OTHERS, ()))
        if flags:
            row["flags"] = flags
        return row
    except Exception as exc:  # one submission must never stop the batch
        return ungraded_row(session, student, job_key, "error",
                            f"not graded yet: the grader failed on this submission "
                            f"({type(exc).__name__}); rerun to grade it", settings.isolation,
                            transient=True)


#: Key of a reference (never a question id) holding the other variants' answers of a batch:
#: ``[[student ids], {question id: answer}]`` for each, to tell whose numbers a wrong answer is.
OTHERS = "@other variants"


def _other_variants(session, questions: dict, answers: dict, others) -> list[str]:
    """For each value question scored below full, the students whose variant it answers."""
    from grader import compare

    flags = []
    for question in session.automatic_questions:
        if question.kind != "value" or questions[question.id]["points"] >= question.points:
            continue
        owners = []
        for students, theirs in others:
            try:
                if question.id in theirs and compare.score(
                        question, answers[question.id], theirs[question.id])[0] >= question.points:
                    owners += students
            except (ValueError, TypeError, KeyError):
                continue
        if owners:
            flags.append(f"{question.id} is the answer of the variant of {', '.join(owners[:3])}"
                         + (f" and {len(owners) - 3} more" if len(owners) > 3 else ""))
    return flags


def write_row(results_dir, key: str, row: dict) -> dict:
    """Write ``row``, its text cleaned, atomically as ``results_dir/<key>.json``; return it.

    Every string (the student id and the messages included) goes through
    :func:`grader.text.clean_tree`, and the answers to manual questions through
    :func:`grader.manual.clean_answers`: no control character (but the line breaks of those
    answers), terminal escape or lone surrogate reaches a result file, whatever the notebook
    or its file name held.
    """
    answers = row.get("answers")
    row = clean_tree({k: v for k, v in row.items() if k != "answers"})
    if answers is not None:  # multi-line text and whole images: cleaned their own way
        row["answers"] = manual.clean_answers(answers)
    write_json_atomically(Path(results_dir) / f"{key}.json", row)
    return row


def grade_one(task) -> dict:
    """Grade one readable submission and write its result file (runs in a local worker).

    ``task`` is ``(student, key, nb, note, job_key, session, reference, settings, results_dir)``;
    the work folder is made in ``results_dir/../.work``.
    """
    student, key, nb, note, job_key, session, reference, settings, results_dir = task
    workroot = Path(results_dir).parent / WORK_FOLDER
    row = compute_row(student, nb, note, job_key, session, reference, settings, workroot)
    return write_row(results_dir, key, row)


def _worker_setup() -> None:
    """Tie each worker to the batch: if the batch dies, so do the worker and its kernels."""
    import ctypes
    import signal
    import warnings

    warnings.simplefilter("ignore", RuntimeWarning)  # the batch already warned, once
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() == 1:
        os._exit(1)


def _pool(workers: int) -> futures.ProcessPoolExecutor:
    """A pool of ``workers`` processes tied to this one.

    Workers are forked when this process runs a single thread (they start at once, with
    every module already imported); otherwise they are spawned (a fork could inherit a lock
    held by another thread).
    """
    import threading

    fork = threading.active_count() == 1 and "fork" in multiprocessing.get_all_start_methods()
    context = multiprocessing.get_context("fork" if fork else "spawn")
    return futures.ProcessPoolExecutor(max_workers=workers, mp_context=context,
                                       initializer=_worker_setup)


def _graded(tasks: list, jobs: int, start_bar):
    """Yield ``(key, row)`` for each task as its row is written, here or in ``jobs`` workers.

    ``start_bar()`` shows the progress bar (a second call does nothing); it is called once
    the workers are started (the bar's monitor thread would otherwise forbid forking them).

    At most ``jobs`` tasks are in the workers at once, so when a worker process dies the
    suspects are just the tasks it may have been running. Each suspect is then graded alone
    in a pool of its own: a task whose lone worker dies twice is ``killed`` (a failure that
    repeats is final), and no submission pays for a neighbour that killed their worker.
    """
    if jobs <= 1 or len(tasks) <= 1:
        start_bar()
        for task in tasks:
            yield task[1], grade_one(task)
        return
    waiting = list(reversed(tasks))
    suspects: list = []
    while waiting:
        with _pool(min(jobs, len(waiting))) as pool:
            running: dict = {}
            start_bar()
            broken = False
            while (waiting or running) and not broken:
                while waiting and len(running) < jobs:
                    task = waiting.pop()
                    running[pool.submit(grade_one, task)] = task
                done, _ = futures.wait(running, return_when=futures.FIRST_COMPLETED)
                for future in done:
                    task = running.pop(future)
                    try:
                        row = future.result()
                    except futures.process.BrokenProcessPool:
                        suspects.append(task)
                        broken = True
                        continue
                    yield task[1], row
            if broken:
                suspects.extend(running.values())
    for task in suspects:
        yield task[1], _graded_alone(task)


def _graded_alone(task) -> dict:
    """Grade one task in a worker of its own, once more if that worker dies; its row."""
    for _ in range(2):
        with _pool(1) as pool:
            try:
                return pool.submit(grade_one, task).result()
            except futures.process.BrokenProcessPool:
                continue
    return write_row(task[8], task[1], ungraded_task_row(
        task, "killed", "the grader's worker process died while grading this submission "
        "alone, twice", attempts=2))


# --------------------------------------------------------------------------- the batch

def grade_folder(session, submissions, out, *, jobs: int | None = None,
                 cell_timeout: float = 60, wall_timeout: float | None = None,
                 limits: jail_module.Limits | None = None, sandbox: str = "auto",
                 force: bool = False, cache_dir=None, progress: bool = True,
                 max_bytes: int = intake.MAX_BYTES, scheduler: str | None = None,
                 students=None, late_policy=None, secret: str | None = None) -> list[dict]:
    """Grade every submission of ``submissions`` for ``session`` into ``out``.

    Parameters
    ----------
    session : grader.authoring.Session
        The session (its source notebook gives the reference answers).
    submissions : path-like
        Folder of ``<student>.ipynb`` files or ``<student>/<any>.ipynb`` folders.
    out : path-like
        Output folder: ``results/``, ``grades.csv``, ``feedback/``, ``summary.html``.
    jobs : int, optional
        Submissions graded at once by local processes (default: the number of cores). Not
        allowed with ``scheduler``, where the workers' threads decide.
    cell_timeout, wall_timeout : float
        Seconds per cell and per notebook (see :func:`grader.run.execute`).
    limits : grader.sandbox.Limits, optional
        Resource limits of each kernel.
    sandbox : {"auto", "bwrap", "none"}
        Isolation level, resolved once for the batch.
    force : bool
        Regrade every submission, even those whose result is up to date.
    students : iterable of str, optional
        Regrade just these student ids (whatever their results), in place: every other
        student keeps the row already in ``out`` (one never graded there stays out), and the
        reports are rebuilt with all of them. An id that is not among the submissions is
        a ``ValueError``.
    cache_dir : path-like, optional
        Where reference answers are cached (default :func:`default_cache_dir`).
    progress : bool
        Show a tqdm progress bar.
    max_bytes : int
        Size cap of a submission file.
    scheduler : str, optional
        Address of a Dask scheduler (``tcp://host:8786``): run the submissions on its
        workers (:mod:`grader.cluster`) instead of local processes. The reference answers
        are still computed here, and every result file is written here.
    secret : str, optional
        The course secret (:mod:`grader.variants`): with it, each student of a session with
        variants is graded on their own variant (derived from their id), the references
        being computed once per variant, in parallel, and a wrong answer that is another
        student's is flagged. Without it, everyone is graded on the default variant.
    late_policy : grader.late.LatePolicy, optional
        The due date and late policy (default: the session's own, if it states one). Each
        row then gets its ``penalty`` and ``late`` (:func:`grader.late.apply`), from the
        time in the LMS manifest or, in a plain folder, the file's time (with a warning).

    Returns
    -------
    list of dict
        The result of every submission, sorted by student.

    Raises
    ------
    GradingError
        When the reference answers cannot be computed, or the Dask scheduler cannot be
        reached (or ``distributed`` is not installed).
    ValueError
        For a missing submissions folder or bad settings.
    """
    if scheduler is not None and jobs is not None:
        raise ValueError("jobs does not apply with a scheduler: the cluster's worker threads "
                         "decide how many submissions run at once")
    if jobs is None:
        jobs = os.cpu_count() or 1
    if jobs < 1:
        raise ValueError(f"jobs must be at least 1, got {jobs}")
    found = submissions_of(submissions)
    only = None if students is None else set(students)
    if only is not None:
        unknown = sorted(only - {entry.student for entry in found})
        if unknown:
            raise ValueError(f"no submission of {', '.join(map(repr, unknown[:5]))} in {submissions}")
    level = jail_module.resolve_level(sandbox)
    settings = Settings(cell_timeout, wall_timeout, limits or jail_module.Limits(), level, max_bytes)
    out = Path(out)
    results_dir = out / "results"
    results_dir.mkdir(parents=True, exist_ok=True)
    if late_policy is None and session.late is not None:
        late_policy = late.make_policy(session.late)
    with _exclusive(out / ".batch.lock"), _runner(scheduler, jobs) as graded:
        plan = variant_plan(session, found, secret)
        rows = _grade_locked(session, found, out, results_dir, settings, graded, force, only,
                             cache_dir, progress, plan, jobs, secret)
        rows = _settle(session, rows, submissions, late_policy, results_dir, plan)
        report.write_reports(session, rows, out)
        return rows


def _carried_code(nb, entry, codes: dict) -> str:
    """What to say when a personalized notebook carries another student's code ("" if not)."""
    carried = variants.code_in(nb)
    if carried is None or not codes or carried == codes.get(entry.student):
        return ""
    owner = next((student for student, code in codes.items() if code == carried), None)
    return ("the notebook was personalized for " + (f"student {owner}" if owner else
                                                   "a student not in this batch")
            + "; graded on its owner's own variant")


def variant_plan(session, found: list, secret: str | None) -> dict:
    """``{submission key: parameter values}`` of each submission's owner (None: no variants)."""
    if not session.variants:
        return {entry.key: None for entry in found}
    if secret is None:
        default = variants.defaults(session.variants)
        return {entry.key: default for entry in found}
    return {entry.key: variants.variant_of(variants.personal_code(secret, entry.student),
                                           session.session_id, session.variants)
            for entry in found}


def _variant_key(values) -> str:
    return "" if values is None else json.dumps(values, sort_keys=True)


def variant_references(session, settings: Settings, plan: dict, cache_dir, workroot,
                       jobs: int, found=()) -> dict:
    """``{variant key: (reference, reference key)}`` for every variant of ``plan``, computed in
    ``jobs`` processes when there are several (each is cached, see :func:`reference_answers`).

    With several variants each reference also holds, under :data:`OTHERS`, the value answers
    of the other variants and whose they are.
    """
    distinct = {_variant_key(v): v for v in plan.values()} or {"": None}
    if len(distinct) == 1:
        (key, values), = distinct.items()
        return {key: reference_answers(session, settings, cache_dir, workroot, values)}
    with _pool(min(jobs, len(distinct))) as pool:
        running = {key: pool.submit(reference_answers, session, settings, cache_dir, workroot,
                                    values) for key, values in distinct.items()}
        done = {key: future.result() for key, future in running.items()}
    owners: dict[str, list] = {}
    for entry in found:
        owners.setdefault(_variant_key(plan.get(entry.key)), []).append(entry.student)
    value_ids = [q.id for q in session.automatic_questions if q.kind == "value"]
    out = {}
    for key, (answers, reference_key) in done.items():
        others = [[owners.get(other, []), {q: theirs[q] for q in value_ids}]
                  for other, (theirs, _) in done.items() if other != key]
        out[key] = ({**answers, OTHERS: others}, reference_key)
    return out


def _settle(session, graded: list, folder, policy, results_dir, plan: dict) -> list:
    """The rows of ``graded`` (``(submission, row)`` pairs) with the lateness of each
    submission under ``policy`` (none when None) and the variant it was graded on, their
    result files rewritten where it changed."""
    times = late.submission_times(folder) if policy is not None else {}
    settled = []
    for entry, row in graded:
        try:
            base = {k: v for k, v in row.items() if k not in ("penalty", "late", "variant")}
            base["total"] = round(sum(q["points"] for q in base["questions"].values()), 6)
            if plan.get(entry.key) is not None:
                base["variant"] = plan[entry.key]
            if policy is not None and entry.path is not None:
                when, source = times.get(entry.student) or (late.file_time(entry.path), "file")
                new = late.apply(base, late.assess(policy, when, session.max_points, source))
            else:
                new = base
        except (AttributeError, KeyError, TypeError):  # a damaged result file: kept as it is
            new = row
        settled.append(new if new == row else write_row(results_dir, entry.key, new))
    return settled


def submissions_of(folder) -> list:
    """The submissions of ``folder``: from its manifest if :func:`grader.lms.collect` wrote
    it (students who sent nothing, or nothing usable, get their row with the reason), else
    as :func:`grader.intake.find_submissions` finds them."""
    from grader import lms

    manifest = lms.read_manifest(folder)
    if manifest is None:
        return intake.find_submissions(folder)
    entries = []
    for student in manifest["students"]:
        if not isinstance(student, dict) or not isinstance(student.get("id"), str):
            continue
        status, file = student.get("status"), student.get("file")
        if status == "collected" and isinstance(file, str) and "/" not in file:
            entries.append(intake.Submission(student["id"], Path(folder) / file))
        elif status == "missing":
            entries.append(intake.Submission(student["id"], None, "nothing submitted (in the "
                                                                   "roster, not in the download)"))
        else:
            notes = [str(n) for n in student.get("notes", []) if isinstance(n, str)]
            entries.append(intake.Submission(student["id"], None,
                                             "; ".join(notes) or "no usable notebook"))
    return sorted(entries, key=lambda entry: entry.student)


@contextlib.contextmanager
def _runner(scheduler: str | None, jobs: int):
    """The function ``graded(tasks, start_bar)`` yielding each task's written row as it ends.

    With a scheduler, the connection is made (or fails) here, before any work is done.
    """
    if scheduler is None:
        yield lambda tasks, start_bar: _graded(tasks, jobs, start_bar)
        return
    from grader import cluster

    with cluster.connect(scheduler) as client:
        yield lambda tasks, start_bar: cluster.graded_on_cluster(client, tasks, start_bar)


@contextlib.contextmanager
def _exclusive(path: Path, wait: float = 10.0):
    """Hold an exclusive lock on ``path`` (one batch per output folder at a time).

    The lock dies with its process, so a batch killed with SIGKILL leaves none behind; a
    new batch waits up to ``wait`` seconds for the workers of a killed one to be gone.
    """
    import fcntl
    import time

    with open(path, "a") as handle:
        deadline = time.monotonic() + wait
        while True:
            try:
                fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if time.monotonic() > deadline:
                    raise GradingError(f"another batch is writing into {path.parent}") from None
                time.sleep(0.1)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def _intake_fingerprint() -> str:
    """Hash of the intake code: a fixed intake regrades what it used to refuse."""
    return hashlib.sha256(Path(intake.__file__).read_bytes()).hexdigest()


def _job_key(digest: str, problem: str, reference_key: str, settings: Settings,
             intake_key: str) -> str:
    """The job key of a submission from the hash of its bytes (no parsing: reruns stay cheap)."""
    return _digest(RESULT_SCHEMA, digest, problem, reference_key, settings.fingerprint(), intake_key)


def _grade_locked(session, found, out, results_dir, settings, graded, force, only, cache_dir,
                  progress, plan, jobs, secret=None):
    """The body of :func:`grade_folder`, run while holding the output folder's lock."""
    from tqdm import tqdm

    level, max_bytes = settings.isolation, settings.max_bytes
    for stale in results_dir.glob(".*.tmp"):
        stale.unlink(missing_ok=True)
    remove_tree(out / WORK_FOLDER)  # left by a killed batch, whatever a notebook put there
    references = variant_references(session, settings, plan, cache_dir, out / WORK_FOLDER, jobs,
                                    found)
    codes = ({entry.student: variants.personal_code(secret, entry.student) for entry in found}
             if secret is not None and session.variants else {})
    intake_key = _intake_fingerprint()
    rows: dict[str, dict] = {}
    tasks = []
    for entry in found:
        path = results_dir / f"{entry.key}.json"
        try:
            previous = _read_json(path)
            if only is not None and entry.student not in only:
                if isinstance(previous, dict):
                    rows[entry.key] = previous  # not asked for: kept as it is
                continue
            values = plan.get(entry.key)
            reference, reference_key = references[_variant_key(values)]
            if entry.problem:
                digest, problem = "", entry.problem
            else:
                digest, problem = intake.file_digest(entry.path, max_bytes)
            job_key = _job_key(digest, problem, reference_key, settings, intake_key)
            if (not force and only is None and isinstance(previous, dict)
                    and previous.get("job_key") == job_key and not previous.get("transient")):
                rows[entry.key] = previous
                continue
            if entry.problem:
                read = intake.Intake(None, entry.problem)
            else:
                read = intake.read_submission(entry.path, session, max_bytes=max_bytes)
                if read.digest and read.digest != digest:  # the file changed in between:
                    job_key = _job_key(read.digest, "", reference_key, settings, intake_key)
            if read.error:
                rows[entry.key] = write_row(results_dir, entry.key, ungraded_row(
                    session, entry.student, job_key, "invalid", read.error, level))
            else:
                note, nb = read.note, read.nb
                if values is not None:
                    note = "; ".join(filter(None, [note, _carried_code(read.nb, entry, codes)]))
                    nb = variants.bind_notebook(read.nb, values)
                tasks.append((entry.student, entry.key, nb, note, job_key, session,
                              reference, settings, str(results_dir)))
        except Exception as exc:  # intake must not raise; if it ever does, only this row fails
            rows[entry.key] = write_row(results_dir, entry.key, ungraded_row(
                session, entry.student, "", "error", f"not graded yet: the grader could not "
                f"read this submission ({type(exc).__name__}); rerun to grade it", level,
                transient=True))

    bar = None

    def start_bar():
        nonlocal bar
        if bar is None:
            bar = tqdm(total=len(found), initial=len(found) - len(tasks), unit="notebook",
                       desc=f"grading {session.session_id}", disable=not progress)

    try:
        for key, row in graded(tasks, start_bar):
            bar.update(1)
            rows[key] = row
    finally:
        if bar is not None:
            bar.close()
    _remove_quietly(out / WORK_FOLDER)
    return [(entry, rows[entry.key]) for entry in found if entry.key in rows]
