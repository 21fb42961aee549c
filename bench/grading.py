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
          scheduler: str | None = None) -> float:
    """Seconds for one run of the grading command line (``--force``: everything is graded)."""
    where = ["--scheduler", scheduler] if scheduler else ["--jobs", str(jobs)]
    command = [sys.executable, "-m", "grader", "grade", key, str(submissions), "--out", str(out),
               *where, "--force", "--solutions", str(session_dir)]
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
    args = parser.parse_args()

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


@contextlib.contextmanager
def local_cluster():
    """The address of a Dask cluster of two one-thread worker processes on 127.0.0.1."""
    import distributed

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host="127.0.0.1", dashboard_address=None) as cluster:
        yield cluster.scheduler_address


if __name__ == "__main__":
    main()
