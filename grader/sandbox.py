"""The jail a submission's kernel runs in: namespaces, read-only binds and resource limits.

Two isolation levels exist.

``"bwrap"``
    The kernel runs inside bubblewrap with new user, pid, ipc, network, uts and (where the
    kernel allows) cgroup namespaces, ``--die-with-parent`` and ``--new-session``. Neither
    the repository (``solutions/``, cached answers), nor other submissions, nor the home
    folder, nor the network are reachable. The kernel talks to the grader over
    jupyter_client's ``ipc`` transport: Unix sockets inside the work folder.
``"none"``
    The kernel runs as a plain child process. Resource limits and the totals still apply,
    but nothing is hidden from it: a loud warning is emitted and every result records the
    level.

What the jail shows (level bwrap). A bind mount is visible inside the jail with its source
path (``/proc/self/mountinfo``), so what is bound is chosen to name no more of the host than
the kernel needs:

* the system folders (``/usr``, ``/bin``, ``/lib``... and a few runtime files of ``/etc``),
  read-only, at their own paths;
* the Python interpreter's folders (the environment's prefix, the base interpreter's, the
  site-packages folders), read-only, at their own paths. A virtual environment inside the
  checkout (``<repo>/.venv``) therefore appears as ``<repo>/.venv``, and ``<repo>`` exists in
  the jail as an empty folder holding only ``.venv``; nothing else of the checkout is there;
* the ``course`` and ``grader`` packages, as a neutral copy of their ``.py`` files
  (:func:`kit_copy`, ``/tmp/gk-kit-<hash>`` on the host), read-only under :data:`KIT_DIR`,
  with the grader's matplotlib font lists in the home folder's cache;
* a private ``/tmp`` and home folder (tmpfs of :data:`TMPFS_SIZE` each), ``/proc`` of the
  jail's own pid namespace, a minimal ``/dev``; the root and ``/dev`` are read-only;
* the submission's work folder, writable, at the short link path :attr:`Jail.path`; its
  host path shows in the jail's mountinfo, so callers keep work folders outside the
  repository (:mod:`grader.batch` uses the system's temporary folder).

Bounds on the submission as a whole. Besides the per-process limits below, the memory of
all the submission's processes together (tmpfs, shared memory and ``memfd`` files included)
is bounded by ``Limits.memory`` and the work folder's total size by ``Limits.disk``. Memory
is bounded by a control group of the jail where the machine lets the grader make one
(:mod:`grader.cgroup`, cgroup v2 or v1; the kernel joins it before ``exec``, so everything
it starts is charged, and the group also caps the task count), else by the watchdog thread
of :mod:`grader.watch`, which polls the jail's processes. The work folder is always measured
by the watchdog. (What polling cannot see is listed in :mod:`grader.watch`; when the
grader is root, System V shared memory is also bounded inside the jail, see
:meth:`Jail.launcher_argv`.) Going over a total kills every process of the jail and records why in
:attr:`Jail.violation`; :attr:`Jail.mechanism` says how memory was bounded. The private
tmpfs are charged to the control group like any shared memory, and the watchdog counts
their used size, so neither can hold memory past the bound.

Why a pid namespace. Without one, a process started by a submission can leave the kernel's
session and outlive it, and a mounted ``/proc`` would show the grader's processes. With one,
the whole namespace dies with its first process, which ``--die-with-parent`` ties to the
grader. ipykernel watches its parent through ``JPY_PARENT_PID`` and would exit at once inside
a pid namespace (its parent looks like pid 1), so that variable is not passed to the jail.

Resource limits (:class:`Limits`) are set before ``exec`` in the launched process: address
space, CPU seconds, file size, open files, no core dumps. The process count is set by the
in-jail launcher (:func:`grader.kernel.main`) because Linux counts it per user *and* per
user namespace; set outside, it would also cap every other process of the same user (the
jail's control group, when there is one, caps its task count as a whole too). The kernel
never runs as the real root: Linux does not enforce the process limit for root, so when the
grader is root the kernel is moved to an unprivileged uid (:data:`JAIL_UID` in the jail, the
host's ``nobody``) in a user namespace of its own.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import resource
import secrets
import stat
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

from grader import watch
from grader.files import remove_tree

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
    memory : int or None
        Total memory of all the submission's processes together, in bytes (default 4 GiB):
        resident memory, shared memory, ``memfd`` files and the jail's private tmpfs
        (``/tmp`` and the home folder). Enforced by a control group where one can be made,
        else by the watchdog (see :attr:`Jail.mechanism`).
    disk : int or None
        Total allocated size of the work folder, in bytes (default 512 MiB), every entry
        counting for at least 4 KiB; enforced by the watchdog (:mod:`grader.watch`).
    cgroup : bool
        Whether to bound the memory with a control group when one can be made; ``False``
        forces the watchdog (used by the tests of both paths).

    Core dumps are always disabled. Going over ``memory`` or ``disk`` kills every process of
    the submission and records why in :attr:`Jail.violation`.
    """

    address_space: int | None = 4 * 1024**3
    cpu_seconds: int | None = None
    processes: int | None = 256
    file_size: int | None = 256 * 1024**2
    open_files: int | None = 1024
    memory: int | None = 4 * 1024**3
    disk: int | None = 512 * 1024**2
    cgroup: bool = True

    def __post_init__(self):
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name == "cgroup":
                if type(value) is not bool:
                    raise ValueError(f"limit cgroup must be True or False, got {value!r}")
            elif value is not None and (type(value) is not int or value <= 0):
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


#: Folder of the kit copy holding the matplotlib font lists.
_FONTS = "matplotlib"


def _kit_files() -> list[tuple[str, Path]]:
    """``(name in the kit copy, host file)`` of what the jail gets of the kit, sorted."""
    files = []
    for name in ("course", "grader"):
        package = _package_dir(name)
        if package is None:
            continue
        for path in package.rglob("*.py"):
            relative = path.relative_to(package)
            if "__pycache__" not in relative.parts and path.is_file() and not path.is_symlink():
                files.append((f"{name}/{relative.as_posix()}", path))
    for font_list in _matplotlib_font_caches():
        files.append((f"{_FONTS}/{font_list.name}", font_list))
    return sorted(files)


def _trusted_folder(path: str) -> bool:
    """Whether ``path`` is a real folder of ours that nobody else may write."""
    try:
        info = os.lstat(path)
    except OSError:
        return False
    return (stat.S_ISDIR(info.st_mode) and info.st_uid == os.geteuid()
            and not info.st_mode & 0o022)


@functools.cache
def kit_copy() -> str:
    """A neutral copy of the kit for the jail to bind: ``/tmp/gk-kit-<hash>``.

    Holds the ``.py`` files of the ``course`` and ``grader`` packages and the grader's
    matplotlib font lists, under a name made of a hash of their content, so that a bind
    mount's source (shown in the jail's ``/proc/self/mountinfo``) names no host folder.
    Made once per content (atomically, shared by concurrent graders), reused while it is
    a folder of the grader's user that nobody else can write; otherwise a private copy is
    made and removed at exit. Copies are small (about a megabyte); those of other contents
    are removed after a day unused (a jail's start marks its copy used). Only ``.py`` files
    are copied: a data file the packages come to need inside the jail must be added to
    :func:`_kit_files`.
    """
    import atexit
    import hashlib

    files = _kit_files()
    digest = hashlib.sha256()
    contents = []
    for name, path in files:
        data = path.read_bytes()
        contents.append((name, data))
        digest.update(name.encode() + b"\0" + len(data).to_bytes(8, "little") + data)
    base = "/tmp" if os.access("/tmp", os.W_OK) else tempfile.gettempdir()
    target = os.path.join(base, f"gk-kit-{digest.hexdigest()[:20]}")
    if _trusted_folder(target):
        return target
    _sweep_old_kits(base)
    build = tempfile.mkdtemp(prefix="gk-kit-new-", dir=base)
    for name, data in contents:
        path = Path(build, name)
        for parent in reversed(path.relative_to(build).parents[:-1]):
            folder = Path(build, parent)
            if not folder.exists():
                folder.mkdir(mode=0o755)
                folder.chmod(0o755)
        path.write_bytes(data)
        path.chmod(0o644)
    os.chmod(build, 0o755)
    try:
        os.rename(build, target)
        return target
    except OSError:
        pass  # another grader made it first, or the name is taken
    if _trusted_folder(target):
        _remove_quietly(build)
        return target
    atexit.register(_remove_quietly, build)
    return build


#: Age in seconds after which an unused kit copy of another content is removed.
_KIT_MAX_AGE = 24 * 3600


def _remove_quietly(path: str) -> None:
    try:
        remove_tree(path)
    except OSError:
        pass


def _sweep(base: str, prefix: str, stale) -> None:
    """Remove the folders ``base/<prefix>*`` that are the grader's own (writable by nobody
    else, see :func:`_trusted_folder`) and for which ``stale(path)`` holds."""
    try:
        entries = [e.path for e in os.scandir(base) if e.name.startswith(prefix)]
    except OSError:
        return
    for path in entries:
        try:
            if _trusted_folder(path) and stale(path):
                remove_tree(path)
        except OSError:
            continue


def _sweep_old_kits(base: str) -> None:
    """Remove the grader's kit copies older than :data:`_KIT_MAX_AGE` (older sources)."""
    now = time.time()
    _sweep(base, "gk-kit-", lambda path: now - os.stat(path).st_mtime > _KIT_MAX_AGE)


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
    def stale(path):
        link = os.path.join(path, "w")
        return os.path.islink(link) and not os.path.exists(link)

    _sweep(base, "gk-", stale)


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
        Random token put in the environment of the kernel (and of bubblewrap) to find the
        jail's processes.
    mechanism : str
        How the total memory is bounded: ``"cgroup v2"``, ``"cgroup v1"`` (a control group
        of the jail, :mod:`grader.cgroup`) or ``"watchdog"`` (polling, :mod:`grader.watch`).
        The work folder's total size is always bounded by the watchdog.
    violation : str or None
        Why the jail killed the submission, in plain words (``"used more than 4.0 GiB of
        memory in total"``, ``"wrote more than 512 MiB into its work folder"``), or ``None``.
        Read while the jail is open, it measures once more first; final once :meth:`close`
        has returned (which measures a last time).
    peak_memory : int or None
        Most memory the submission's processes held together, in bytes, as measured by the
        control group or sampled by the watchdog (``None`` if not measured).
    peak_disk : int
        Largest size of the work folder the watchdog measured, in bytes (its walk stops
        once past ``Limits.disk``, so this is at most just over the cap).

    Notes
    -----
    Use as a context manager, or call :meth:`close` to stop the watchdog, kill every process
    of the jail, remove its control group and link, and close the namespace descriptor.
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
        self._find = watch.Finder(self._token_entry())
        self._userns_fd: int | None = None
        self._group = None
        self._watchdog = None
        self._closed = False
        self._drop_privileges = False
        base = "/tmp" if os.access("/tmp", os.W_OK) else tempfile.gettempdir()
        _sweep_stale_links(base)
        self._link_dir = tempfile.mkdtemp(prefix="gk-", dir=base)
        self.path = os.path.join(self._link_dir, "w")
        try:
            os.symlink(self.workdir, self.path)
            self._drop_privileges = level == "bwrap" and running_as_root()
            if self._drop_privileges:
                self._userns_fd = _make_user_namespace()
                os.chown(self.workdir, HOST_UID_FOR_ROOT, HOST_UID_FOR_ROOT)
            self._group = _make_group(limits)
            self.mechanism = f"cgroup v{self._group.version}" if self._group else "watchdog"
            self._watchdog = watch.Watchdog(self._find, str(self.workdir), limits.memory,
                                            limits.disk, self._group, self._kill_all)
            self._watchdog.start()
        except BaseException:
            self.close()
            raise

    @property
    def violation(self) -> str | None:
        """Why the jail killed the submission, or ``None`` (see the class docstring).

        While the jail is open, reading it measures once more (a few milliseconds), so that
        what happened since the watchdog's last poll counts: a submission found over a bound
        now is killed and the reason returned.
        """
        watchdog = self._watchdog
        if watchdog is None:
            return None
        if not self._closed:
            try:
                watchdog.check()
            except Exception:  # a failed measurement leaves the polls' verdict
                pass
        return watchdog.violation

    @property
    def peak_memory(self) -> int | None:
        """Most memory measured so far, in bytes (see the class docstring)."""
        return None if self._watchdog is None else self._watchdog.peak_memory

    @property
    def peak_disk(self) -> int:
        """Largest work folder size measured so far, in bytes (see the class docstring)."""
        return 0 if self._watchdog is None else self._watchdog.peak_disk

    def _token_entry(self) -> bytes:
        return f"{TOKEN_VARIABLE}={self.token}".encode()

    # -- context manager -------------------------------------------------------------
    def __enter__(self) -> "Jail":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _kill_all(self) -> None:
        """SIGKILL every process of the jail: its control group's, then those the finder
        the watchdog uses finds (carrying the token, or descendants), until none is left."""
        if self._group is not None:
            self._group.kill()
        watch.kill_found(self._find)

    def close(self) -> None:
        """Stop the watchdog (measuring one last time), kill every process of the jail,
        remove its control group, close the namespace descriptor and remove the link.

        Afterwards :attr:`violation` and the peaks are final."""
        if self._closed:
            return
        self._closed = True
        watchdog = self._watchdog
        try:
            if watchdog is not None:
                watchdog.stop()
                try:
                    watchdog.check()
                except Exception:
                    pass
            self._kill_all()
        finally:
            if self._group is not None:
                self._group.remove()
            if self._userns_fd is not None:
                os.close(self._userns_fd)
                self._userns_fd = None
            _remove_quietly(self._link_dir)

    # -- launch ------------------------------------------------------------------------
    def grant(self, path) -> None:
        """Make a file the grader wrote in the work folder readable by the kernel's user."""
        if self._drop_privileges:
            os.chown(path, HOST_UID_FOR_ROOT, HOST_UID_FOR_ROOT)

    def launcher_argv(self) -> list[str]:
        """The command that starts an ipykernel through :func:`grader.kernel.main`.

        When the grader is root (level bwrap), the launcher is root of the jail's user
        namespace for a moment: it then bounds System V shared memory in the jail's own IPC
        namespace (``--shm-pages``: ``kernel.shm_rmid_forced = 1``, so a segment dies with its
        last attachment and is always in some process's resident memory, which the watchdog
        counts; ``kernel.shmall``: all segments together within ``Limits.memory``), before it
        drops to :data:`JAIL_UID`. The host's settings are untouched.
        """
        argv = [sys.executable, "-m", "grader.kernel"]
        if self.limits.processes is not None:
            argv += ["--processes", str(self.limits.processes)]
        if self._drop_privileges:
            argv += ["--user", str(JAIL_UID)]
            for folder in ("/tmp", JAIL_HOME, f"{JAIL_HOME}/.cache", f"{JAIL_HOME}/.cache/matplotlib"):
                argv += ["--writable", folder]
            if self.limits.memory is not None:
                argv += ["--shm-pages", str(max(1, self.limits.memory // resource.getpagesize()))]
        return argv + ["--"]

    def wrap(self, argv: list[str]) -> list[str]:
        """The full command: ``argv`` itself (level none) or inside bubblewrap."""
        if self.level == "none":
            return list(argv)
        return self._bwrap_args() + ["--"] + list(argv)

    def popen_options(self) -> dict:
        """Keyword arguments for :class:`subprocess.Popen` (env, cwd, preexec_fn, pass_fds).

        The ``preexec_fn`` moves the child into the jail's control group (if any), then sets
        the limits, before ``exec``; a failure to join fails the launch.
        """
        limits = self.limits
        group = self._group
        if self.level == "none":
            env = {k: v for k, v in os.environ.items() if not k.startswith("JPY_")}
            env.update(_thread_variables())
        else:
            env = {"PATH": "/usr/bin:/bin"}
        # bubblewrap and the jail's init carry the token too: every process of the jail is
        # one of them or a descendant (see grader.watch.jail_processes).
        env[TOKEN_VARIABLE] = self.token

        def prepare():
            if group is not None:
                group.join()
            apply_limits(limits)

        options = {"env": env, "cwd": self.path, "preexec_fn": prepare}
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
                 "--unshare-cgroup-try", "--hostname", "grader", "--die-with-parent",
                 "--new-session"]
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
        kit = kit_copy()
        if not os.path.isdir(kit):  # removed under a long-running grader: make it again
            kit_copy.cache_clear()
            kit = kit_copy()
        try:
            os.utime(kit)  # in use: not old (see _sweep_old_kits)
        except OSError:
            pass
        for name in ("course", "grader"):
            if os.path.isdir(os.path.join(kit, name)):
                args += ro_bind(os.path.join(kit, name), f"{KIT_DIR}/{name}")
        repo = repository_root()
        if repo is not None and any(_inside(str(repo), b) for b in bound):
            args += ["--tmpfs", str(repo)]  # never let a bound folder show the repository
        cache = f"{JAIL_HOME}/.cache/matplotlib"
        fonts = os.path.join(kit, _FONTS)
        for name in sorted(os.listdir(fonts)) if os.path.isdir(fonts) else []:
            args += ro_bind(os.path.join(fonts, name), f"{cache}/{name}")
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


def _make_group(limits: Limits):
    """The jail's control group, or ``None`` (none wanted, or none can be made here)."""
    from grader import cgroup

    if not limits.cgroup or (limits.memory is None and limits.processes is None):
        return None
    place = cgroup.detect()
    if place is None:
        return None
    tasks = None if limits.processes is None else limits.processes + cgroup.PIDS_SLACK
    try:
        return cgroup.Group(place, limits.memory, tasks)
    except OSError:
        return None


def _thread_variables() -> dict[str, str]:
    """One BLAS/OpenMP thread per kernel: parallelism comes from grading several at once."""
    return {name: "1" for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")}


# --------------------------------------------------------------------------- processes

def kill_tagged(token: str) -> int:
    """SIGKILL every process whose environment carries ``token``, and their descendants;
    return how many (:func:`grader.watch.kill_found`, until a pass finds none)."""
    return watch.kill_found(watch.Finder(f"{TOKEN_VARIABLE}={token}".encode()))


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
