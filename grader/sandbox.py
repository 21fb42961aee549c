"""The jail a submission's kernel runs in: namespaces, read-only binds and resource limits.

Two isolation levels exist.

``"bwrap"``
    The kernel runs inside bubblewrap with new user, pid, ipc, network and uts namespaces,
    ``--die-with-parent`` and ``--new-session``. The jail sees the Python environment and
    the system libraries read-only, the ``course`` and ``grader`` package folders read-only
    under a neutral path (:data:`KIT_DIR`), a private ``/tmp`` and home folder (size-capped
    tmpfs), and the submission's work folder as its only writable host folder. Neither the
    repository (``solutions/``, cached answers), nor other submissions, nor the home folder,
    nor the network are reachable. The kernel talks to the grader over jupyter_client's
    ``ipc`` transport: Unix sockets inside the work folder.
``"none"``
    The kernel runs as a plain child process. Resource limits still apply, but nothing is
    hidden from it: a loud warning is emitted and every result records the level.

Why a pid namespace. Without one, a process started by a submission can leave the kernel's
session and outlive it, and a mounted ``/proc`` would show the grader's processes. With one,
the whole namespace dies with its first process, which ``--die-with-parent`` ties to the
grader. ipykernel watches its parent through ``JPY_PARENT_PID`` and would exit at once inside
a pid namespace (its parent looks like pid 1), so that variable is not passed to the jail.

Resource limits (:class:`Limits`) are set before ``exec`` in the launched process: address
space, CPU seconds, file size, open files, no core dumps. The process count is set by the
in-jail launcher (:func:`main`) because Linux counts it per user *and* per user namespace;
set outside, it would also cap every other process of the same user. The kernel never runs
as the real root: Linux does not enforce the process limit for root, so when the grader is
root the kernel is moved to an unprivileged uid (:data:`JAIL_UID` in the jail, the host's
``nobody``) in a user namespace of its own.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import resource
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

#: The bubblewrap binary.
BWRAP = "/usr/bin/bwrap"
#: Where the ``course`` and ``grader`` packages appear inside the jail (put on PYTHONPATH).
KIT_DIR = "/opt/course-kit"
#: The kernel's home folder inside the jail (a private tmpfs).
JAIL_HOME = "/home/student"
#: The uid and gid of the kernel inside the jail when the grader runs as root.
JAIL_UID = 1000
#: The host uid and gid the jail's :data:`JAIL_UID` maps to when the grader runs as root.
HOST_UID_FOR_ROOT = 65534
#: Size of each private tmpfs (``/tmp`` and the home folder), in bytes.
TMPFS_SIZE = 256 * 1024**2
#: Environment variable carrying a per-kernel token, used to find stray processes.
TOKEN_VARIABLE = "COURSE_GRADER_JAIL"
#: The isolation levels, strongest first.
LEVELS = ("bwrap", "none")
#: Host folders bound read-only for the system libraries (those that exist).
_SYSTEM_DIRS = ("/usr", "/bin", "/sbin", "/lib", "/lib32", "/lib64", "/libx32")
#: Host files and folders of /etc the runtime may read (those that exist).
_ETC_ENTRIES = ("/etc/ld.so.cache", "/etc/ld.so.conf", "/etc/ld.so.conf.d", "/etc/localtime",
                "/etc/alternatives", "/etc/fonts", "/etc/mime.types")
#: Variables of the grader's environment passed on to the jailed kernel.
_PASSED_VARIABLES = ("MPLBACKEND", "TZ")


@dataclasses.dataclass(frozen=True)
class Limits:
    """Resource limits of one kernel (``None``: leave the inherited limit, but see CPU).

    Attributes
    ----------
    address_space : int or None
        Virtual memory of each process, in bytes (default 4 GiB).
    cpu_seconds : int or None
        CPU time of each process, in seconds; ``None`` lets :func:`grader.run.execute` use
        the notebook's wall-clock limit plus a minute (a backstop: the wall clock rules).
    processes : int or None
        Processes and threads the kernel may run at once, beyond those its user already runs
        in the same user namespace.
    file_size : int or None
        Largest file a process may write, in bytes.
    open_files : int or None
        Open file descriptors per process.

    Core dumps are always disabled.
    """

    address_space: int | None = 4 * 1024**3
    cpu_seconds: int | None = None
    processes: int | None = 256
    file_size: int | None = 256 * 1024**2
    open_files: int | None = 1024

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if value is not None and (type(value) is not int or value <= 0):
                raise ValueError(f"limit {field.name} must be a positive int or None, got {value!r}")


def _set_limit(which: int, value: int | None) -> None:
    if value is None:
        return
    _, hard = resource.getrlimit(which)
    if hard != resource.RLIM_INFINITY:
        value = min(value, hard)
    resource.setrlimit(which, (value, value))


def apply_limits(limits: Limits) -> None:
    """Set every limit of ``limits`` but the process count on the calling process.

    Meant to run in the child between ``fork`` and ``exec`` (``preexec_fn``).
    """
    resource.setrlimit(resource.RLIMIT_CORE, (0, 0))
    _set_limit(resource.RLIMIT_AS, limits.address_space)
    _set_limit(resource.RLIMIT_CPU, limits.cpu_seconds)
    _set_limit(resource.RLIMIT_FSIZE, limits.file_size)
    _set_limit(resource.RLIMIT_NOFILE, limits.open_files)


def _count_processes(uid: int) -> int:
    """Number of tasks (threads included) of real user ``uid`` visible in ``/proc``."""
    count = 0
    for entry in os.scandir("/proc"):
        if not entry.name.isdigit():
            continue
        try:
            with open(f"/proc/{entry.name}/status", "rb") as status:
                fields = dict(line.split(b":", 1) for line in status if b":" in line)
            if int(fields[b"Uid"].split()[0]) == uid:
                count += int(fields[b"Threads"])
        except (OSError, KeyError, ValueError):
            continue
    return count


def running_as_root() -> bool:
    """Whether the grader runs as the real root (whose process count Linux never limits)."""
    return os.geteuid() == 0


# --------------------------------------------------------------------------- jail layout

def _package_dir(name: str) -> Path | None:
    """Folder of the installed package ``name`` (wherever an editable install points).

    Only a regular package (a folder with ``__init__.py``) counts: a folder of the same name
    elsewhere on ``sys.path`` (a test folder, say) can make ``name`` a namespace package whose
    first portion is not the package.  The grader's own folder is the one holding this file.
    """
    import importlib.util

    if name == __package__:
        return Path(__file__).resolve().parent
    spec = importlib.util.find_spec(name)
    if spec is None or not spec.submodule_search_locations:
        return None
    for location in spec.submodule_search_locations:
        if (Path(location) / "__init__.py").is_file():
            return Path(location).resolve()
    return None


def repository_root() -> Path | None:
    """The source tree holding the ``course`` package, if it is a checkout (editable install)."""
    course = _package_dir("course")
    if course is None:
        return None
    root = course.parent
    markers = ("solutions", "pyproject.toml", ".git")
    return root if any((root / marker).exists() for marker in markers) else None


def _python_dirs() -> list[str]:
    """Host folders holding the interpreter and its packages, outermost only."""
    candidates = {sys.prefix, sys.exec_prefix, sys.base_prefix, sys.base_exec_prefix,
                  str(Path(os.path.realpath(sys.executable)).parent.parent)}
    for entry in sys.path:
        if entry and Path(entry).name in ("site-packages", "dist-packages") and Path(entry).is_dir():
            candidates.add(entry)
    resolved = sorted({os.path.realpath(p) for p in candidates if os.path.isdir(p)}, key=len)
    outer: list[str] = []
    for path in resolved:
        if not any(path == o or path.startswith(o.rstrip("/") + "/") for o in outer):
            outer.append(path)
    return outer


def _matplotlib_font_caches() -> list[Path]:
    """The grader's matplotlib font lists, shared read-only to spare each kernel a rebuild."""
    base = os.environ.get("MPLCONFIGDIR") or os.path.join(
        os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "matplotlib")
    try:
        return sorted(Path(base).glob("fontlist-v*.json"))
    except OSError:
        return []


def _inside(path: str, folder: str) -> bool:
    return path == folder or path.startswith(folder.rstrip("/") + "/")


def _make_user_namespace() -> int:
    """A user namespace mapping 0 to root and :data:`JAIL_UID` to the host's nobody.

    Only used when the grader is root: bubblewrap enters it (``--userns``), binds what it
    needs as root, and the in-jail launcher then drops to :data:`JAIL_UID`, whose process
    count Linux does enforce. Returns an open file descriptor of the namespace.
    """
    helper = ("import ctypes,sys\n"
              "if ctypes.CDLL(None,use_errno=True).unshare(0x10000000):sys.exit(1)\n"
              "sys.stdout.write('R\\n');sys.stdout.flush();sys.stdin.read()\n")
    child = subprocess.Popen([sys.executable, "-S", "-c", helper], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, env={})
    try:
        if child.stdout.readline() != b"R\n":
            raise OSError("could not create a user namespace")
        mapping = f"0 0 1\n{JAIL_UID} {HOST_UID_FOR_ROOT} 1\n"
        for name in ("uid_map", "gid_map"):
            with open(f"/proc/{child.pid}/{name}", "w") as handle:
                handle.write(mapping)
        return os.open(f"/proc/{child.pid}/ns/user", os.O_RDONLY | os.O_CLOEXEC)
    finally:
        child.stdin.close()
        child.wait()
        child.stdout.close()


def _sweep_stale_links(base: str) -> None:
    """Remove the link folders of jails whose grader was killed (their work folder is gone)."""
    try:
        entries = [e for e in os.scandir(base) if e.name.startswith("gk-")]
    except OSError:
        return
    for entry in entries:
        try:
            link = os.path.join(entry.path, "w")
            if (entry.is_dir(follow_symlinks=False) and entry.stat().st_uid == os.geteuid()
                    and os.path.islink(link) and not os.path.exists(link)):
                shutil.rmtree(entry.path, ignore_errors=True)
        except OSError:
            continue


class Jail:
    """The launch recipe of one kernel: command prefix, environment, limits, folders.

    Parameters
    ----------
    level : {"bwrap", "none"}
        Isolation level (see the module docstring); use :func:`resolve_level` first.
    workdir : path-like
        The submission's work folder on the host: the kernel's current folder, the only
        writable host folder of the jail, and where the connection file and sockets live.
    limits : Limits
        Resource limits of the kernel.

    Attributes
    ----------
    path : str
        The work folder as both the kernel and the grader name it: a short link
        ``/tmp/gk-XXXX/w`` (Unix socket paths are limited to about 100 characters), which
        inside the jail is a bind of ``workdir``.
    token : str
        Random token put in the kernel's environment to find stray processes (level none).

    Notes
    -----
    Use as a context manager, or call :meth:`close` to remove the link, close the namespace
    descriptor and kill whatever process still carries the token.
    """

    def __init__(self, level: str, workdir, limits: Limits):
        if level not in LEVELS:
            raise ValueError(f"unknown isolation level {level!r}; expected one of {LEVELS}")
        self.level = level
        self.limits = limits
        self.workdir = Path(workdir).resolve()
        if not self.workdir.is_dir():
            raise ValueError(f"work folder {self.workdir} does not exist")
        self.token = secrets.token_hex(16)
        self._userns_fd: int | None = None
        base = "/tmp" if os.access("/tmp", os.W_OK) else tempfile.gettempdir()
        _sweep_stale_links(base)
        self._link_dir = tempfile.mkdtemp(prefix="gk-", dir=base)
        self.path = os.path.join(self._link_dir, "w")
        os.symlink(self.workdir, self.path)
        self._drop_privileges = level == "bwrap" and running_as_root()
        if self._drop_privileges:
            self._userns_fd = _make_user_namespace()
            os.chown(self.workdir, HOST_UID_FOR_ROOT, HOST_UID_FOR_ROOT)

    # -- context manager -------------------------------------------------------------
    def __enter__(self) -> "Jail":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Kill stray processes, close the namespace descriptor and remove the link."""
        kill_tagged(self.token)
        if self._userns_fd is not None:
            os.close(self._userns_fd)
            self._userns_fd = None
        shutil.rmtree(self._link_dir, ignore_errors=True)

    # -- launch ------------------------------------------------------------------------
    def grant(self, path) -> None:
        """Make a file the grader wrote in the work folder readable by the kernel's user."""
        if self._drop_privileges:
            os.chown(path, HOST_UID_FOR_ROOT, HOST_UID_FOR_ROOT)

    def launcher_argv(self) -> list[str]:
        """The command that starts an ipykernel through :func:`main` (before the kernel's args)."""
        argv = [sys.executable, "-m", "grader.sandbox"]
        if self.limits.processes is not None:
            argv += ["--processes", str(self.limits.processes)]
        if self._drop_privileges:
            argv += ["--user", str(JAIL_UID)]
            for folder in ("/tmp", JAIL_HOME, f"{JAIL_HOME}/.cache", f"{JAIL_HOME}/.cache/matplotlib"):
                argv += ["--writable", folder]
        return argv + ["--"]

    def wrap(self, argv: list[str]) -> list[str]:
        """The full command: ``argv`` itself (level none) or inside bubblewrap."""
        if self.level == "none":
            return list(argv)
        return self._bwrap_args() + ["--"] + list(argv)

    def popen_options(self) -> dict:
        """Keyword arguments for :class:`subprocess.Popen` (env, cwd, preexec_fn, pass_fds)."""
        limits = self.limits
        if self.level == "none":
            env = {k: v for k, v in os.environ.items() if not k.startswith("JPY_")}
            env.update(_thread_variables())
            env[TOKEN_VARIABLE] = self.token
        else:
            env = {"PATH": "/usr/bin:/bin"}
        options = {"env": env, "cwd": self.path, "preexec_fn": lambda: apply_limits(limits)}
        if self._userns_fd is not None:
            options["pass_fds"] = (self._userns_fd,)
        return options

    def _bwrap_args(self) -> list[str]:
        args = [BWRAP]
        if self._userns_fd is not None:
            args += ["--userns", str(self._userns_fd)]
        else:
            args += ["--unshare-user"]
        args += ["--unshare-ipc", "--unshare-net", "--unshare-uts", "--unshare-pid",
                 "--hostname", "grader", "--die-with-parent", "--new-session"]
        args += ["--size", str(TMPFS_SIZE), "--perms", "1777", "--tmpfs", "/tmp",
                 "--size", str(TMPFS_SIZE), "--perms", "0755", "--tmpfs", JAIL_HOME,
                 "--proc", "/proc", "--dev", "/dev"]
        bound: list[str] = []
        made: set[str] = {"/", "/tmp", JAIL_HOME}

        def parents(dest: str) -> list[str]:
            # bubblewrap creates missing parents of a mount point with mode 0700, which
            # the unprivileged kernel could not cross: create them world-readable first.
            out = []
            for parent in reversed(Path(dest).parents):
                name = str(parent)
                if name not in made and not any(_inside(name, b) for b in bound):
                    made.add(name)
                    out += ["--perms", "0755", "--dir", name]
            return out

        def ro_bind(source: str, dest: str) -> list[str]:
            return parents(dest) + ["--ro-bind", source, dest]

        for folder in _SYSTEM_DIRS:
            if os.path.islink(folder):
                args += ["--symlink", os.readlink(folder), folder]
            elif os.path.isdir(folder):
                args += ro_bind(folder, folder)
                bound.append(folder)
        for entry in _ETC_ENTRIES:
            if os.path.exists(entry):
                args += ro_bind(entry, entry)
        for folder in _python_dirs():
            if not any(_inside(folder, b) for b in bound):
                args += ro_bind(folder, folder)
                bound.append(folder)
        for name in ("course", "grader"):
            package = _package_dir(name)
            if package is not None:
                args += ro_bind(str(package), f"{KIT_DIR}/{name}")
        repo = repository_root()
        if repo is not None and any(_inside(str(repo), b) for b in bound):
            args += ["--tmpfs", str(repo)]  # never let a bound folder show the repository
        cache = f"{JAIL_HOME}/.cache/matplotlib"
        for font_list in _matplotlib_font_caches():
            args += ro_bind(str(font_list), f"{cache}/{font_list.name}")
        args += parents(self.path) + ["--bind", str(self.workdir), self.path, "--chdir", self.path]
        # Nothing but the sized tmpfs and the work folder stays writable (bubblewrap's own
        # root and /dev are unbounded tmpfs).
        args += ["--remount-ro", "/dev", "--remount-ro", "/"]
        env = {"PATH": f"{os.path.dirname(sys.executable)}:/usr/local/bin:/usr/bin:/bin",
               "HOME": JAIL_HOME, "USER": "student", "LOGNAME": "student", "LANG": "C.UTF-8",
               "PYTHONPATH": KIT_DIR, "PYTHONNOUSERSITE": "1", "TMPDIR": "/tmp",
               "PYDEVD_DISABLE_FILE_VALIDATION": "1", TOKEN_VARIABLE: self.token,
               **_thread_variables(),
               **{k: os.environ[k] for k in _PASSED_VARIABLES if k in os.environ}}
        args += ["--clearenv"]
        for key, value in env.items():
            args += ["--setenv", key, value]
        return args


def _thread_variables() -> dict[str, str]:
    """One BLAS/OpenMP thread per kernel: parallelism comes from grading several at once."""
    return {name: "1" for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}


# --------------------------------------------------------------------------- processes

def kill_tagged(token: str) -> int:
    """SIGKILL every process whose environment carries ``token``; return how many.

    Scans ``/proc`` until a pass finds none (a process may fork while being killed).
    """
    needle = f"{TOKEN_VARIABLE}={token}".encode()
    killed = 0
    for _ in range(100):
        found = 0
        for entry in os.scandir("/proc"):
            if not entry.name.isdigit() or int(entry.name) == os.getpid():
                continue
            try:
                with open(f"/proc/{entry.name}/environ", "rb") as handle:
                    if needle not in handle.read().split(b"\0"):
                        continue
                os.kill(int(entry.name), signal.SIGKILL)
                found += 1
            except (OSError, ValueError):
                continue
        killed += found
        if not found:
            break
    return killed


# --------------------------------------------------------------------------- levels

@functools.cache
def bwrap_usable() -> bool:
    """Whether a kernel can run inside bubblewrap here (probed once per process)."""
    if not os.access(BWRAP, os.X_OK):
        return False
    with tempfile.TemporaryDirectory(prefix="grader-probe-") as workdir:
        try:
            with Jail("bwrap", workdir, Limits()) as jail:
                code = "import zmq, ipykernel"
                argv = jail.wrap(jail.launcher_argv() + ["--probe", "-c", code])
                options = jail.popen_options()
                done = subprocess.run(argv, capture_output=True, timeout=60, **options)
        except (OSError, subprocess.SubprocessError):
            return False
    return done.returncode == 0


def warn_unsandboxed(reason: str) -> None:
    """Emit the loud warning of isolation level none."""
    message = ("\n" + "!" * 78 + "\nGRADER SANDBOX DISABLED: " + reason +
               "\nSubmissions run with resource limits only: they can read the solutions, the "
               "cached\nanswers, other submissions and your files, and reach the network.\n"
               + "!" * 78)
    warnings.warn(message, RuntimeWarning, stacklevel=2)


def resolve_level(requested: str) -> str:
    """Turn ``"auto"``, ``"bwrap"`` or ``"none"`` into the level to use.

    ``"auto"`` gives ``"bwrap"`` when it works, else ``"none"`` with a warning. ``"bwrap"``
    raises :class:`RuntimeError` when bubblewrap does not work. ``"none"`` warns.
    """
    if requested not in ("auto", *LEVELS):
        raise ValueError(f"unknown sandbox {requested!r}; expected auto, bwrap or none")
    if requested in ("auto", "bwrap") and bwrap_usable():
        return "bwrap"
    if requested == "bwrap":
        raise RuntimeError(f"bubblewrap ({BWRAP}) cannot start a jailed kernel on this machine")
    warn_unsandboxed("requested with --sandbox none" if requested == "none"
                     else f"bubblewrap ({BWRAP}) is missing or unusable")
    if running_as_root():
        warnings.warn("the grader runs as root without a sandbox: the process limit is not "
                      "enforced for root", RuntimeWarning, stacklevel=2)
    return "none"


# --------------------------------------------------------------------------- launcher

def main(argv: list[str] | None = None) -> None:
    """In-jail launcher: finish the limits, drop root if asked, then become the ipykernel.

    ``python -m grader.sandbox [--processes N] [--user UID] [--writable DIR]... -- ARGS``,
    where ARGS are ipykernel's (``-f connection_file ...``); ``--probe -c CODE`` runs CODE
    instead of a kernel (used by :func:`bwrap_usable`).
    """
    import argparse

    args = list(sys.argv[1:] if argv is None else argv)
    split = args.index("--") if "--" in args else len(args)
    parser = argparse.ArgumentParser(prog="python -m grader.sandbox")
    parser.add_argument("--processes", type=int)
    parser.add_argument("--user", type=int)
    parser.add_argument("--writable", action="append", default=[])
    options = parser.parse_args(args[:split])
    rest = args[split + 1:]
    if options.user is not None:
        for folder in options.writable:
            if os.path.isdir(folder):
                os.chown(folder, options.user, options.user)
        os.setgroups([])
        os.setresgid(options.user, options.user, options.user)
        os.setresuid(options.user, options.user, options.user)
    if options.processes is not None:
        uid = os.getuid()
        _set_limit(resource.RLIMIT_NPROC, options.processes + _count_processes(uid))
    if rest[:1] == ["--probe"]:
        exec(compile(rest[2], "<probe>", "exec"), {})
        return
    sys.argv = ["ipykernel_launcher", *rest]
    from ipykernel import kernelapp

    kernelapp.launch_new_instance()


if __name__ == "__main__":
    main()
