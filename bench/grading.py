"""Speed of batch grading against bare notebook execution, measured side by side in one run.

Run:  python bench/grading.py [--copies 20] [--repeat 1] [--session SOURCE.ipynb]

Three figures for the same ``--copies`` notebooks (copies of a session's solution):

1. bare execution: one Python process running each notebook serially with nbclient's
   ``NotebookClient``, default kernel, no limits (the floor: kernel start-up, the cells,
   shutdown);
2. ``python -m grader grade ... --jobs 1 --force``: the real command line, end to end
   (interpreter start, jail, extraction cell, scoring, result files and reports);
3. the same with ``--jobs 2``;
4. with ``--cluster``: the same on a Dask ``LocalCluster`` of two worker processes of one
   thread each (``--scheduler ADDRESS``), the cost of sending the work as JSON to workers
   instead of a local pool (same machine, same parallelism; the cluster's start-up is not
   timed, its workers' first imports are).

With ``--variants``, instead: the cost of per-student variants (``grader.variants``), on the
fixture session H97 (or ``--session``, which must declare variants): ``--copies`` students graded
on one variant (no secret) and on their own variants (with a secret), the references cached:
grading itself should cost the same; and the references from an empty cache, for the
default variant alone and for every student's variant as the batch computes them: one
solution run per distinct variant, shared by the jobs, and nothing else.

Printed: total and per-notebook seconds, grading per notebook relative to bare execution
(target at most 1.25 with one job) and the throughput of two jobs relative to one (target at
least 1.7 on a two-core machine), and how much parallelism the machine offers at the time
(two CPU-bound processes against one). The reference answers are computed once beforehand (they
are cached by the grader and would be shared by every batch of the session). With
``--repeat R`` the three runs are repeated R times, interleaved, and the best of each kept.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # this checkout's grader, whatever the installed one
DEFAULT_SOURCE = REPO / "tests" / "fixtures" / "session" / "solutions" / "fixture.ipynb"


#: The bare baseline, run as its own process like the grading command (imports included).
BARE = """
import sys
import nbformat
from nbclient import NotebookClient
for path in sys.argv[1:]:
    nb = nbformat.read(path, as_version=4)
    NotebookClient(nb, timeout=60, kernel_name="python3", allow_errors=True).execute()
"""


def bare(paths: list[Path]) -> float:
    """Seconds to execute every notebook serially with plain nbclient, in a fresh process."""
    start = time.perf_counter()
    done = subprocess.run([sys.executable, "-c", BARE, *map(str, paths)],
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    elapsed = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"bare execution failed:\n{done.stderr[-2000:]}")
    return elapsed


def parallelism() -> float:
    """Throughput of two CPU-bound processes at once relative to one (2.0 on two idle cores).

    Printed next to the figures: other work on the machine caps what ``--jobs 2`` can gain.
    """
    burn = [sys.executable, "-c", "s = 0\nfor i in range(15_000_000):\n    s += i"]

    def run(n: int) -> float:
        start = time.perf_counter()
        for process in [subprocess.Popen(burn) for _ in range(n)]:
            process.wait()
        return time.perf_counter() - start

    return 2 * run(1) / run(2)


def grade(session_dir: Path, key: str, submissions: Path, out: Path, jobs: int,
          scheduler: str | None = None, extra=()) -> float:
    """Seconds for one run of the grading command line (``--force``: everything is graded)."""
    where = ["--scheduler", scheduler] if scheduler else ["--jobs", str(jobs)]
    command = [sys.executable, "-m", "grader", "grade", key, str(submissions), "--out", str(out),
               *where, "--force", "--solutions", str(session_dir), *extra]
    start = time.perf_counter()
    done = subprocess.run(command, capture_output=True, text=True, cwd=REPO)
    elapsed = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"grading failed ({done.returncode}):\n{done.stderr[-2000:]}")
    return elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copies", type=int, default=20)
    parser.add_argument("--repeat", type=int, default=1, help="rounds; the best of each is kept")
    parser.add_argument("--session", type=Path, default=DEFAULT_SOURCE,
                        help="a session source notebook (default: the grader's fixture)")
    parser.add_argument("--cluster", action="store_true",
                        help="also grade on a local Dask cluster of two one-thread workers")
    parser.add_argument("--variants", action="store_true",
                        help="time a class on its own variants against a class on one")
    args = parser.parse_args()
    if args.variants:
        return variants_bench(args.session if args.session != DEFAULT_SOURCE else VARIANT_SOURCE,
                              args.copies)

    from grader import authoring, sandbox

    session = authoring.load_session(args.session)
    level = sandbox.resolve_level("auto")
    with tempfile.TemporaryDirectory(prefix="grading-bench-") as tmp:
        root = Path(tmp)
        solutions = root / "solutions"
        solutions.mkdir()
        shutil.copy(args.session, solutions / args.session.name)
        submissions = root / "submissions"
        submissions.mkdir()
        paths = []
        for i in range(args.copies):
            paths.append(submissions / f"student{i:02d}.ipynb")
            shutil.copy(args.session, paths[-1])
        empty = root / "empty"
        empty.mkdir()
        grade(solutions, session.session_id, empty, root / "warm", 1)  # caches the reference

        t_bare = t_one = t_two = t_dask = float("inf")
        spare = parallelism()
        for _ in range(max(1, args.repeat)):
            t_bare = min(t_bare, bare(paths))
            t_one = min(t_one, grade(solutions, session.session_id, submissions, root / "out1", 1))
            t_two = min(t_two, grade(solutions, session.session_id, submissions, root / "out2", 2))
            if args.cluster:  # started for its run only: idle, it would still slow the others
                with local_cluster() as address:
                    t_dask = min(t_dask, grade(solutions, session.session_id, submissions,
                                               root / "out3", 2, address))
        grades = (root / "out1" / "grades.csv").read_text()
        assert grades == (root / "out2" / "grades.csv").read_text()
        if args.cluster:
            assert grades == (root / "out3" / "grades.csv").read_text()

    n = args.copies
    full = grades.count(f",{session.max_points:g},{session.max_points:g},ok,")
    print(f"session {session.session_id} ({session.name}), {n} copies of the solution, "
          f"sandbox {level}, {os.cpu_count()} cores; {full}/{n} graded full marks")
    print(f"{'':28}{'total s':>9}{'per notebook s':>16}{'ratio':>8}")
    print(f"{'bare nbclient, serial':28}{t_bare:9.2f}{t_bare / n:16.3f}{1:8.2f}")
    print(f"{'grade --jobs 1':28}{t_one:9.2f}{t_one / n:16.3f}{t_one / t_bare:8.2f}"
          "   (target <= 1.25 x bare)")
    print(f"{'grade --jobs 2':28}{t_two:9.2f}{t_two / n:16.3f}{t_two / t_bare:8.2f}")
    print(f"throughput of --jobs 2 over --jobs 1: {t_one / t_two:.2f} x   (target >= 1.7 x)")
    if args.cluster:
        print(f"{'grade --scheduler (2 x 1)':28}{t_dask:9.2f}{t_dask / n:16.3f}{t_dask / t_bare:8.2f}"
              f"   ({t_dask / t_two:.2f} x --jobs 2; same grades.csv)")
    print(f"(two CPU-bound processes on this machine right now: {spare:.2f} x the throughput of one)")


VARIANT_SOURCE = REPO / "tests" / "fixtures" / "session" / "solutions" / "shop.ipynb"


def variants_bench(source: Path, copies: int, jobs: int = 2) -> None:
    """Print the cost of grading ``copies`` students on their own variants (module docstring)."""
    import json

    from grader import authoring, variants

    session = authoring.load_session(source)
    if not session.variants:
        raise SystemExit(f"{source} declares no variants")
    with tempfile.TemporaryDirectory(prefix="variants-bench-") as tmp:
        root = Path(tmp)
        solutions = root / "solutions"
        solutions.mkdir()
        shutil.copy(source, solutions / source.name)
        submissions = root / "submissions"
        submissions.mkdir()
        ids = [f"student{i:03d}" for i in range(copies)]
        for sid in ids:
            shutil.copy(source, submissions / f"{sid}.ipynb")
        secret = root / "secret"
        secret.write_text(variants.new_secret() + "\n")
        distinct = {json.dumps(variants.variant_of(variants.personal_code(
            secret.read_text().strip(), sid), session.session_id, session.variants),
            sort_keys=True) for sid in ids}

        run = (solutions, session.session_id, submissions)
        mine = ("--secret", str(secret))
        t_one = grade(*run, root / "one", jobs)                  # warms the default's reference
        t_own = grade(*run, root / "own", jobs, extra=mine)      # warms every variant's
        t_one = min(t_one, grade(*run, root / "one", jobs))
        t_own = min(t_own, grade(*run, root / "own", jobs, extra=mine))
        graded = (root / "own" / "grades.csv").read_text()
        t_ref1, t_refs = references_time(session, secret.read_text().strip(), ids, jobs)
    v = len(distinct)
    full = graded.count(f",{session.max_points:g},{session.max_points:g},ok,")
    expected = v * t_ref1 / min(jobs, v)
    print(f"session {session.session_id} ({session.name}), {copies} students, {v} distinct "
          f"variants, --jobs {jobs}; {full}/{copies} graded full marks on their own variant")
    print(f"grading, references cached: one variant {t_one:.2f} s, own variants {t_own:.2f} s: "
          f"{t_own / t_one:.2f} x   (target about 1: no cost beyond the references)")
    print(f"references from a cold cache: one run {t_ref1:.2f} s; {v} variants {t_refs:.2f} s, "
          f"where {v} runs shared by {min(jobs, v)} jobs would take {expected:.2f} s: ratio "
          f"{t_refs / expected:.2f}   (target about 1: one run per variant, no more)")


def references_time(session, secret: str, ids: list, jobs: int) -> tuple[float, float]:
    """Seconds for the reference of the default variant, and for those of every student's
    variant (computed as the batch does, in ``jobs`` processes), from empty caches."""
    from grader import batch, intake, sandbox, variants

    settings = batch.Settings(60.0, None, sandbox.Limits(), sandbox.resolve_level("auto"),
                              intake.MAX_BYTES)
    found = [intake.Submission(sid, None) for sid in ids]
    plans = ({e.key: variants.defaults(session.variants) for e in found},
             batch.variant_plan(session, found, secret))
    times = []
    for plan in plans:
        with tempfile.TemporaryDirectory(prefix="references-") as cache:
            start = time.perf_counter()
            batch.variant_references(session, settings, plan, cache, None, jobs, found)
            times.append(time.perf_counter() - start)
    return times[0], times[1]


@contextlib.contextmanager
def local_cluster():
    """The address of a Dask cluster of two one-thread worker processes on 127.0.0.1."""
    import distributed

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        yield cluster.scheduler_address


if __name__ == "__main__":
    main()
