"""The kernel's jail: what a jailed process can see, write, reach and leave behind.

Most checks run a short Python program through the jail's own launcher (the very command
that starts a kernel, with ``--probe`` instead of ipykernel), so they cost a fraction of a
second each. The survivor test starts real kernels.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import nbformat
import pytest

from grader import run, sandbox
from grading_support import FIXTURE, REPO, processes_with

needs_bwrap = pytest.mark.skipif(not sandbox.bwrap_usable(), reason="bubblewrap is unusable here")


def probe(level: str, workdir: Path, code: str, limits=sandbox.Limits()) -> dict:
    """Run ``code`` through the jail's launcher; it must print one JSON line, returned."""
    with sandbox.Jail(level, workdir, limits) as jail:
        argv = jail.wrap(jail.launcher_argv() + ["--probe", "-c", code])
        done = subprocess.run(argv, capture_output=True, text=True, timeout=60,
                              **jail.popen_options())
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def test_limits_reject_nonsense():
    with pytest.raises(ValueError, match="address_space"):
        sandbox.Limits(address_space=0)
    with pytest.raises(ValueError, match="processes"):
        sandbox.Limits(processes=2.5)


def test_unknown_levels_are_refused(tmp_path):
    with pytest.raises(ValueError, match="sandbox"):
        sandbox.resolve_level("docker")
    with pytest.raises(ValueError, match="isolation level"):
        sandbox.Jail("chroot", tmp_path, sandbox.Limits())


def test_level_none_warns_loudly():
    with pytest.warns(RuntimeWarning) as record:
        assert sandbox.resolve_level("none") == "none"
    assert any("SANDBOX DISABLED" in str(w.message) for w in record)


def test_auto_is_bwrap_when_usable():
    expected = "bwrap" if sandbox.bwrap_usable() else "none"
    if expected == "none":
        with pytest.warns(RuntimeWarning):
            assert sandbox.resolve_level("auto") == "none"
    else:
        assert sandbox.resolve_level("auto") == "bwrap"


@needs_bwrap
def test_bwrap_command_exposes_packages_not_the_repository(tmp_path):
    with sandbox.Jail("bwrap", tmp_path, sandbox.Limits()) as jail:
        argv = jail.wrap(["true"])
    for flag in ("--unshare-net", "--unshare-ipc", "--unshare-uts", "--unshare-pid",
                 "--die-with-parent", "--new-session", "--clearenv"):
        assert flag in argv
    destinations = [argv[i + 2] for i, a in enumerate(argv) if a in ("--bind", "--ro-bind")]
    assert f"{sandbox.KIT_DIR}/course" in destinations
    assert f"{sandbox.KIT_DIR}/grader" in destinations
    writable = [argv[i + 2] for i, a in enumerate(argv) if a == "--bind"]
    assert writable == [jail.path]
    sources = [argv[i + 1] for i, a in enumerate(argv) if a in ("--bind", "--ro-bind")]
    assert str(REPO) not in sources and str(REPO / "solutions") not in sources
    # Of the repository, only the interpreter's folders are bound (the kit is a copy).
    assert [s for s in sources if inside(s, str(REPO)) and not in_interpreter(s)] == []


def inside(path: str, folder: str) -> bool:
    return path == folder or path.startswith(folder.rstrip("/") + "/")


#: The interpreter's folders, as the jail binds them (resolved).
INTERPRETER = sorted({os.path.realpath(p) for p in (sys.prefix, sys.exec_prefix,
                                                    sys.base_prefix, sys.base_exec_prefix)})


def in_interpreter(path: str) -> bool:
    return any(inside(path, folder) for folder in INTERPRETER)


def expected_repository_listing() -> list[str]:
    """What listing the repository gives in the jail: the first component of each
    interpreter folder inside it (``.venv`` for a venv in the checkout), else nothing."""
    repo = os.path.realpath(REPO)
    return sorted({Path(f).relative_to(repo).parts[0] for f in INTERPRETER
                   if inside(f, repo) and f != repo})


@needs_bwrap
def test_jail_hides_the_host_and_limits_resources(tmp_path):
    secret = FIXTURE / "solutions" / "fixture.ipynb"
    code = f"""
import json, os, resource, socket
facts = {{}}
facts["secret"] = os.path.exists({str(secret)!r})
repo = {str(REPO)!r}
facts["repo_listing"] = sorted(os.listdir(repo)) if os.path.isdir(repo) else []
facts["repo_entries"] = [n for n in ("solutions", ".git", "pyproject.toml", ".grader-cache",
                                     "course", "grader", "tests")
                         if os.path.lexists(os.path.join(repo, n))]
facts["mounts"] = [line.split()[3:5] for line in open("/proc/self/mountinfo")]
facts["home"] = os.path.expanduser("~")
facts["root_home_listing"] = os.path.isdir("/root") and sorted(os.listdir("/root"))
facts["uid"] = os.getuid()
import course, grader
facts["course"] = course.__file__
facts["grader"] = grader.__file__
facts["pids"] = len([p for p in os.listdir("/proc") if p.isdigit()])
facts["limits"] = {{n: resource.getrlimit(getattr(resource, "RLIMIT_" + n))[0]
                   for n in ("AS", "CPU", "FSIZE", "NOFILE", "CORE", "NPROC")}}
def writable(path):
    try:
        with open(path, "w") as f:
            f.write("x")
        return True
    except OSError:
        return False
facts["write_work"] = writable("here.txt")
facts["write_tmp"] = writable("/tmp/t.txt")
facts["write_home"] = writable(os.path.expanduser("~/h.txt"))
facts["write_usr"] = writable("/usr/evil.txt")
facts["write_python"] = writable(os.path.join(os.path.dirname(os.__file__), "evil.py"))
s = socket.socket()
s.settimeout(2)
try:
    s.connect(("1.1.1.1", 80))
    facts["internet"] = True
except OSError:
    facts["internet"] = False
facts["hostname"] = socket.gethostname()
print(json.dumps(facts))
"""
    limits = sandbox.Limits(address_space=3 * 2**30, cpu_seconds=77, processes=50,
                            file_size=5 * 2**20, open_files=300)
    facts = probe("bwrap", tmp_path, code, limits)
    assert facts["secret"] is False
    # The repository is absent, or (venv in the checkout) an empty parent of the venv.
    assert facts["repo_listing"] == expected_repository_listing()
    assert facts["repo_entries"] == []
    repo = os.path.realpath(REPO)
    leaks = [path for mount in facts["mounts"] for path in mount
             if inside(path, repo) and not in_interpreter(path)]
    assert leaks == []
    assert facts["home"] == sandbox.JAIL_HOME
    assert facts["course"].startswith(sandbox.KIT_DIR + "/course/")
    assert facts["grader"].startswith(sandbox.KIT_DIR + "/grader/")
    assert facts["pids"] <= 3  # the jail's init, the probe, perhaps bubblewrap's monitor
    if sandbox.running_as_root():
        assert facts["uid"] == sandbox.JAIL_UID
    got = facts["limits"]
    assert got["AS"] == limits.address_space and got["CPU"] == limits.cpu_seconds
    assert got["FSIZE"] == limits.file_size and got["NOFILE"] == limits.open_files
    assert got["CORE"] == 0 and limits.processes <= got["NPROC"] <= limits.processes + 5
    assert facts["write_work"] and facts["write_tmp"] and facts["write_home"]
    assert not facts["write_usr"] and not facts["write_python"]
    assert (tmp_path / "here.txt").read_text() == "x"
    assert facts["internet"] is False and facts["hostname"] == "grader"


def test_level_none_still_applies_limits(tmp_path):
    code = ("import json, resource\n"
            "print(json.dumps([resource.getrlimit(resource.RLIMIT_AS)[0],"
            " resource.getrlimit(resource.RLIMIT_CORE)[0]]))")
    assert probe("none", tmp_path, code, sandbox.Limits(address_space=3 * 2**30)) == [3 * 2**30, 0]


@needs_bwrap
def test_loopback_of_the_host_is_unreachable(tmp_path):
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(1)
    server.settimeout(0.5)
    port = server.getsockname()[1]
    code = ("import json, socket\ns = socket.socket()\ns.settimeout(2)\n"
            f"try:\n    s.connect(('127.0.0.1', {port}))\n    ok = True\n"
            "except OSError:\n    ok = False\nprint(json.dumps(ok))")
    try:
        assert probe("bwrap", tmp_path, code) is False
        with pytest.raises(socket.timeout):
            server.accept()
        # The same program reaches the server without the jail: the check can fail.
        assert probe("none", tmp_path, code) is True
    finally:
        server.close()


ESCAPE = """
import os, subprocess
# Leave the kernel's session twice over, ignoring SIGTERM and SIGHUP: a daemon.
if os.fork() == 0:
    os.setsid()
    if os.fork() == 0:
        os.execv("/bin/sh", ["sh", "-c", "trap '' TERM HUP; exec sleep {marker}"])
    os._exit(0)
subprocess.Popen(["sleep", "{marker}"], start_new_session=True)
print("started")
"""


@pytest.mark.parametrize("level", [pytest.param("bwrap", marks=needs_bwrap), "none"])
def test_no_process_outlives_its_kernel(tmp_path, level):
    marker = f"{4000 + os.getpid() % 1000}.{len(level)}25"
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(ESCAPE.format(marker=marker))])
    with pytest.warns(RuntimeWarning) if level == "none" else _nothing():
        result = run.execute(nb, tmp_path, cell_timeout=20, sandbox=level)
    assert result.status == "ok", result.message
    assert "started" in result.nb.cells[0].outputs[0]["text"]
    deadline = time.monotonic() + 5
    while processes_with(marker) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert processes_with(marker) == []


class _nothing:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _alive(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie is not)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as handle:
            text = handle.read()
    except OSError:
        return False
    return text[text.rindex(b")") + 2:][:1] not in (b"Z", b"X")


def test_kill_tagged_finds_processes_by_token_and_their_children(tmp_path):
    token = "t" * 32
    env = dict(os.environ, **{sandbox.TOKEN_VARIABLE: token})
    # The tagged process starts a child with an empty environment: found as a descendant.
    code = ("import subprocess, time\n"
            "child = subprocess.Popen(['sleep', '60'], env={})\n"
            "print(child.pid, flush=True)\n"
            "time.sleep(60)")
    tagged = subprocess.Popen([sys.executable, "-c", code], env=env, stdout=subprocess.PIPE)
    bystander = subprocess.Popen(["sleep", "60"])
    try:
        grandchild = int(tagged.stdout.readline())
        assert _alive(grandchild)
        assert sandbox.kill_tagged(token) >= 2
        assert tagged.wait(timeout=5) == -9
        deadline = time.monotonic() + 5
        while _alive(grandchild) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(grandchild)
        assert bystander.poll() is None  # untagged and unrelated: left alone
    finally:
        for process in (tagged, bystander):
            if process.poll() is None:
                process.kill()
            process.wait()
        tagged.stdout.close()
