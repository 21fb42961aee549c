"""Run the submissions of a batch on the workers of an existing Dask distributed cluster.

``python -m grader grade SESSION SUBMISSIONS --out OUT --scheduler tcp://HOST:8786`` (or
``grader.batch.grade_folder(..., scheduler=...)``) grades exactly as a local batch does, but
each submission's kernel runs on a cluster worker. The grading machine (the *client*) keeps
everything else: it reads the submissions, computes (and caches) the reference answers, and
writes every result file and report. The rows, job keys and files are those of a local run.

What a worker needs
-------------------
- Python with this course kit installed at the same version as on the grading machine
  (``pip install 'cr15-course-kit[cluster]'``). The client sends the fingerprints of its
  ``course`` and ``grader`` sources with every task, and a worker whose sources differ
  grades nothing: it answers that it runs another version.
- A working bubblewrap (``/usr/bin/bwrap``, with unprivileged user namespaces allowed), since
  the isolation level chosen on the client (``--sandbox``) applies on every worker. A worker
  where bubblewrap does not work never falls back to unsandboxed grading: the submission's
  row says so (status ``"error"``) and a rerun grades it again.
- To be started as ``dask worker tcp://HOST:8786 --nthreads N``. Dask runs one task per
  worker thread and each task runs one kernel (a process of its own, with single-threaded
  numerical libraries), so ``N`` is the number of kernels the machine should run at once:
  about one per core. No shared file system is needed: a worker only uses a temporary work
  folder per submission, removed afterwards.

The grading machine needs bubblewrap as well: it resolves the isolation level and computes
the reference answers under that same level, as a local run does.

The scheduler (``dask scheduler``) reschedules a task whose worker died up to
``distributed.scheduler.allowed-failures`` times (Dask's default is 3); start it with
``DASK_DISTRIBUTED__SCHEDULER__ALLOWED_FAILURES=1`` to retry such a submission once, as the
local run does. After that, the submission gets a ``"killed"`` row and the batch goes on.

What crosses the wire, and why JSON
-----------------------------------
The client sends one JSON text per submission (:func:`task_json`): the submission notebook,
the session source notebook (the worker rebuilds the :class:`~grader.authoring.Session` with
:func:`grader.authoring.parse_session` and checks its hash), the reference answers, the
settings as a dict, and the student id, file key, job key and intake note. The worker
function :func:`grade_json` runs the very code of a local run
(:func:`grader.batch.compute_row`) and returns the result row as JSON text, which the client
checks (:func:`accept_row`) before writing it. Dask moves Python objects with pickle, and
unpickling can run arbitrary code; a submission is untrusted, so nothing derived from it
travels as a Python object: only plain strings go out and come back, and the client parses
and validates what it receives. JSON also keeps the two sides independent of each other's
Python classes.

Resuming
--------
Each row is written atomically on the client as soon as its result arrives, under the same
job key as a local run: a batch killed at any moment and rerun (on the cluster or locally)
grades only what is missing or changed. Rows recording a failure of the machinery (a worker
without bubblewrap or with another kit version, a task the cluster could not run) are marked
``"transient"`` and graded again on a rerun.

Flow control: at most twice as many submissions as the cluster has worker threads are handed
to the scheduler at once; the others wait on the client, so a class of thousands does not
sit in the scheduler's memory.
"""

from __future__ import annotations

import contextlib
import json
import math
import secrets
import socket
import warnings

from grader import skip_unused_import_cost

# A Dask worker imports this module to run grade_json: spare it a second of unused imports.
skip_unused_import_cost()

from grader import batch  # noqa: E402  (after the line above, which must precede nbformat)

#: Version of the task and answer layout exchanged with the workers.
PROTOCOL = 1
#: Seconds to reach the scheduler before giving up.
CONNECT_TIMEOUT = 10.0
#: Largest answer accepted from a worker, in characters (a row is a few kilobytes).
MAX_ROW_CHARS = 1_000_000
#: Submissions handed to the scheduler at once, per worker thread of the cluster.
TASKS_PER_THREAD = 2
#: The error raised when ``distributed`` is missing.
MISSING_DISTRIBUTED = ("grading on a cluster needs distributed: "
                       "pip install 'cr15-course-kit[cluster]'")


# --------------------------------------------------------------------------- both sides

def kit_fingerprint() -> dict:
    """Hashes of the code that decides a grade: the ``course`` and ``grader`` sources.

    The grader's sources include the extraction code run in the kernels.
    """
    import grader

    return {"course": batch.library_fingerprint(), "grader": batch.sources_fingerprint(grader)}


def session_source(session) -> str:
    """The session's source notebook as JSON text (what :func:`grade_json` rebuilds it from)."""
    import nbformat

    return nbformat.writes(session.notebook)


def task_json(task, shared: dict | None = None) -> str:
    """The JSON text sent to a worker for one submission.

    Parameters
    ----------
    task : tuple
        A task of :mod:`grader.batch`: ``(student, key, nb, note, job_key, session,
        reference, settings, results_dir)`` (``results_dir`` stays on the client).
    shared : dict, optional
        The part common to every task of the batch (:func:`shared_part`); computed here
        when not given.

    Returns
    -------
    str
        A JSON object: ``protocol``, ``student``, ``key``, ``job_key``, ``note``,
        ``notebook`` (the submission), ``session`` (``source``: the source notebook as
        JSON text; ``source_hash``), ``reference``, ``settings``, ``settings_fingerprint``,
        ``kit``.
    """
    student, key, nb, note, job_key, session, reference, settings, _ = task
    if shared is None:
        shared = shared_part(session, reference, settings)
    own = {} if reference is shared["reference"] or reference == shared["reference"] else {
        "reference": reference}  # a variant of its own (grader.variants)
    return json.dumps({**shared, "student": student, "key": key, "job_key": job_key,
                       "note": note, "notebook": nb, **own}, ensure_ascii=False)


def shared_part(session, reference: dict, settings) -> dict:
    """The fields of :func:`task_json` that are the same for every submission of a batch."""
    return {"protocol": PROTOCOL,
            "session": {"source": session_source(session), "source_hash": session.source_hash},
            "reference": reference, "settings": settings.to_dict(),
            "settings_fingerprint": settings.fingerprint(), "kit": kit_fingerprint()}


# --------------------------------------------------------------------------- worker side

def _problem(message: str) -> str:
    return json.dumps({"problem": message})


def grade_json(task_text: str) -> str:
    """Grade one submission on a worker: JSON text in (:func:`task_json`), JSON text out.

    The answer is the result row of :func:`grader.batch.compute_row`, or
    ``{"problem": message}`` when this worker must not grade (another kit version, a
    session it rebuilds differently, bubblewrap not working while the batch asked for it,
    a malformed task). It never raises, and never grades with less isolation than asked.
    """
    host = socket.gethostname()
    try:
        task = json.loads(task_text)
        if not isinstance(task, dict) or task.get("protocol") != PROTOCOL:
            return _problem(f"the grader on worker {host} speaks task protocol {PROTOCOL}, "
                            "not the client's; install the same kit version there")
        theirs, ours = task["kit"], kit_fingerprint()
        differ = sorted(name for name in ours if theirs.get(name) != ours[name])
        if differ:
            return _problem(f"worker {host} runs another version of the course kit "
                            f"({', '.join(differ)} code differs); install the grading "
                            "machine's version there and rerun")
        import nbformat

        from grader import authoring
        from grader import sandbox as jail_module

        session = authoring.parse_session(nbformat.reads(task["session"]["source"], as_version=4))
        if session.source_hash != task["session"]["source_hash"]:
            return _problem(f"worker {host} rebuilds a different session source (another "
                            "nbformat version?); install the same versions there")
        settings = batch.Settings.from_dict(task["settings"])
        if settings.fingerprint() != task["settings_fingerprint"]:
            return _problem(f"worker {host} reads the settings differently; install the same "
                            "kit version there")
        if settings.isolation == "bwrap" and not jail_module.bwrap_usable():
            return _problem(f"bubblewrap ({jail_module.BWRAP}) cannot start a jailed kernel "
                            f"on worker {host}, and this batch runs every kernel in the "
                            "sandbox; install bubblewrap there (unprivileged user namespaces "
                            "allowed) and rerun")
        nb = nbformat.from_dict(task["notebook"])
        student, job_key, note = task["student"], task["job_key"], task["note"]
        reference = task["reference"]
    except Exception as exc:  # a malformed task: say so rather than fail the task
        return _problem(f"worker {host} could not read the task ({type(exc).__name__}: "
                        f"{str(exc)[:200]})")
    row = batch.compute_row(student, nb, note, job_key, session, reference, settings)
    return json.dumps(row, ensure_ascii=False)


# --------------------------------------------------------------------------- client side

def _is_real(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _row_problem(row: dict, session, student: str, job_key: str, isolation: str) -> str:
    """What is wrong with a row sent back by a worker ("" when it is well formed)."""
    from grader.run import STATUSES

    keys = set(row)
    if not batch.ROW_KEYS <= keys or not keys <= batch.ROW_KEYS | {"transient", "answers", "flags"}:
        return "unexpected keys"
    if "flags" in row and not (isinstance(row["flags"], list)
                               and all(isinstance(f, str) for f in row["flags"])):
        return "wrong flags"
    manual_ids = {q.id for q in session.manual_questions}
    if "answers" in row and not (isinstance(row["answers"], dict)
                                 and set(row["answers"]) == manual_ids):
        return "wrong answers to the manual questions"
    if row["status"] not in (*STATUSES, "transient") or not isinstance(row["message"], str):
        return "a wrong status or message"
    if row.get("transient", True) is not True:
        return "a wrong transient flag"
    if type(row["attempts"]) is not int or not 1 <= row["attempts"] <= batch.MAX_ATTEMPTS:
        return "a wrong number of attempts"
    if not _is_real(row["seconds"]) or row["seconds"] < 0:
        return "a wrong duration"
    questions = row["questions"]
    if not isinstance(questions, dict) or set(questions) != set(session.ids):
        return "the wrong questions"
    for question in session.questions:
        item = questions[question.id]
        if not (isinstance(item, dict) and set(item) == {"points", "max", "message"}
                and _is_real(item["points"]) and 0 <= item["points"] <= question.points
                and item["max"] == question.points and isinstance(item["message"], str)):
            return f"a wrong score for {question.id}"
    # The row this very task gives with these scores: the rest (schema, student, job key,
    # session, isolation, total, max) must be exactly that.
    expected = batch.result_row(session, student, job_key, row["status"], row["message"],
                                isolation, questions, row["seconds"], row["attempts"])
    for name, value in expected.items():
        if row[name] != value or type(row[name]) is bool:
            return f"a wrong {name}"
    return ""


def accept_row(answer, task) -> dict:
    """The row to write for the worker's ``answer`` to ``task``.

    A well-formed row for this very task (student, job key, session, isolation, scores
    within their bounds) is returned as is; a worker's ``{"problem": ...}`` or anything
    malformed gives a transient ``"error"`` row saying why.
    """
    student, _, _, _, job_key, session, _, settings, _ = task

    def failed(message: str) -> dict:
        return batch.ungraded_task_row(task, "error", f"not graded: {message}", transient=True)

    if not isinstance(answer, str):
        return failed("the worker did not answer with JSON text")
    if len(answer) > MAX_ROW_CHARS:
        return failed("the worker's answer is oversized")
    try:
        row = json.loads(answer)
    except (ValueError, RecursionError):
        return failed("the worker's answer is not valid JSON")
    if not isinstance(row, dict):
        return failed("the worker's answer is not a JSON object")
    if set(row) == {"problem"} and isinstance(row["problem"], str):
        return failed(row["problem"][:1000])
    problem = _row_problem(row, session, student, job_key, settings.isolation)
    if problem:
        return failed(f"the worker sent back a malformed result ({problem})")
    return row


def _distributed():
    try:
        import distributed
    except ImportError:
        raise batch.GradingError(MISSING_DISTRIBUTED) from None
    return distributed


@contextlib.contextmanager
def connect(address: str, timeout: float | None = None):
    """A Dask client connected to the scheduler at ``address``, closed on exit.

    Raises
    ------
    grader.batch.GradingError
        When ``distributed`` is not installed, or the scheduler cannot be reached within
        ``timeout`` seconds (default :data:`CONNECT_TIMEOUT`).
    """
    distributed = _distributed()
    timeout = CONNECT_TIMEOUT if timeout is None else timeout
    refused = _refused(address, timeout)
    if refused:
        raise batch.GradingError(f"cannot reach the Dask scheduler at {address}: {refused}")
    try:
        client = distributed.Client(address, timeout=timeout, set_as_default=False)
    except Exception as exc:  # OSError, TimeoutError, ValueError for a malformed address...
        detail = str(exc) or type(exc).__name__
        raise batch.GradingError(f"cannot reach the Dask scheduler at {address}: "
                                 f"{detail}") from None
    try:
        yield client
    finally:
        client.close()


def _refused(address: str, timeout: float) -> str:
    """Why a plain TCP address certainly cannot be reached ("" if it may be, or is not TCP).

    Dask keeps retrying a refused connection until its timeout; a closed port or an unknown
    host is reported at once instead.
    """
    scheme, _, rest = address.rpartition("://")
    if scheme not in ("", "tcp"):
        return ""
    host, _, port = rest.rpartition(":")
    host = host.strip("[]")
    if not host or not port.isdigit():
        return "the address has no port (write tcp://HOST:PORT; Dask's usual port is 8786)"
    try:
        with socket.create_connection((host, int(port)), timeout=timeout):
            return ""
    except ConnectionRefusedError:
        return "connection refused (is the scheduler running, on that port?)"
    except socket.gaierror as exc:
        return f"unknown host {host!r} ({exc.strerror})"
    except OSError:  # a timeout or an unreachable network: let Dask report it
        return ""


def _threads(client) -> int:
    try:
        return sum(client.nthreads().values())
    except Exception:  # the scheduler is busy or gone: the next result will tell
        return 0


def graded_on_cluster(client, tasks: list, start_bar):
    """Yield ``(key, row)`` for each task as its result arrives from the cluster, once written.

    Parameters
    ----------
    client : distributed.Client
        Connected to the cluster (:func:`connect`).
    tasks : list of tuple
        Tasks of :mod:`grader.batch` (see :func:`task_json`).
    start_bar : callable
        Shows the progress bar (called once, before any task is handed out).

    Notes
    -----
    A task that fails on the cluster (its worker died past the scheduler's allowed
    failures, or it could not run) never stops the batch: a dead worker gives a
    ``"killed"`` row, another failure a second attempt, then a transient ``"error"`` row.
    Losing the scheduler itself stops the batch with :class:`grader.batch.GradingError`;
    every row already written is kept.
    """
    distributed = _distributed()
    start_bar()
    if not tasks:
        return
    if not _threads(client):
        warnings.warn("the Dask cluster has no workers yet: the submissions wait for some",
                      RuntimeWarning, stacklevel=2)
    _, _, _, _, _, session, reference, settings, _ = tasks[0]
    shared = shared_part(session, reference, settings)
    batch_id = secrets.token_hex(4)
    waiting = list(reversed(tasks))
    running: dict = {}
    attempts: dict[str, int] = {}
    done = distributed.as_completed(loop=client.loop)

    def submit(task) -> None:
        key = task[1]
        attempts[key] = attempts.get(key, 0) + 1
        future = client.submit(grade_json, task_json(task, shared), pure=False, retries=0,
                               key=f"grade-{batch_id}-{key}-{attempts[key]}")
        running[future] = task
        done.add(future)

    def refill() -> None:
        room = max(2, TASKS_PER_THREAD * _threads(client)) - len(running)
        for _ in range(min(room, len(waiting))):
            submit(waiting.pop())

    try:
        refill()
        for future in done:
            task = running.pop(future)
            try:
                row = accept_row(future.result(), task)
            except distributed.KilledWorker:
                # The scheduler already retried it: a failure that repeats is final.
                row = batch.ungraded_task_row(task, "killed", "the Dask worker grading this "
                                              "submission died, on every attempt", attempts=2)
            except Exception as exc:
                if client.status != "running":
                    raise batch.GradingError(
                        f"lost the Dask scheduler ({type(exc).__name__}); the results so far "
                        "are saved: rerun the same command to grade the rest") from None
                if attempts[task[1]] < 2:
                    submit(task)
                    continue
                row = batch.ungraded_task_row(task, "error", "not graded: the cluster could "
                                              f"not run this submission ({type(exc).__name__}: "
                                              f"{str(exc)[:200]})", transient=True)
            row = batch.write_row(task[8], task[1], row)
            refill()
            yield task[1], row
    finally:
        if running:
            client.cancel(list(running))
