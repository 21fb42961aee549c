"""Control groups bounding the total memory and process count of one jail.

A jail's kernel joins a control group of its own between ``fork`` and ``exec``
(:meth:`Group.join`, called from the ``preexec_fn`` of :class:`grader.sandbox.Jail`), so
bubblewrap, the kernel and everything they start are charged together: anonymous memory,
tmpfs and ``memfd`` pages (shared memory, charged to the group of the process that first
touches them), System V shared memory, page cache, kernel memory; and the number of tasks.

Both hierarchies are supported and chosen at run time:

cgroup v2
    A ``cgroup2`` mount whose ``cgroup.controllers`` offers ``memory``. The group is made
    below the grader's own cgroup when that one already delegates ``memory`` to its children
    (``cgroup.subtree_control``), else below the root of the mount (writable by root only).
    Limits: ``memory.max``, ``memory.swap.max = 0``, ``memory.oom.group = 1`` (an
    out-of-memory kill takes the whole group), ``pids.max``.
cgroup v1
    A ``cgroup`` mount with the ``memory`` controller (and, if mounted, ``pids``). The group
    is made below the grader's own group of each hierarchy, else below the hierarchy's root.
    Limits: ``memory.limit_in_bytes`` and ``memory.memsw.limit_in_bytes`` (memory plus swap,
    where swap accounting exists), ``pids.max``.

Which one works is found once per process by :func:`detect`: it makes a probe group and
moves a short-lived child into it. When the grader is not root, or runs in a container whose
cgroup file system is read-only, no group can be made and :func:`detect` returns ``None``;
:mod:`grader.watch` then bounds the jail by polling instead.

Group names are ``gk-<grader pid>-<random>``; a group whose grader process is gone is removed
(its processes killed) when the next group is made in the same place.
"""

from __future__ import annotations

import dataclasses
import errno
import functools
import os
import secrets
import subprocess
import time

from grader import watch

#: Prefix of the groups made here.
PREFIX = "gk-"
#: Tasks a jail may run beyond :attr:`grader.sandbox.Limits.processes` (bubblewrap's two
#: processes and the kernel's own threads).
PIDS_SLACK = 32


def _mounts() -> list[tuple[str, str, set[str]]]:
    """``(mount point, file system type, super options)`` of the cgroup mounts."""
    try:
        table = watch.mounts()
    except OSError:
        return []
    return [(point, kind, options) for _, point, kind, options in table
            if kind in ("cgroup", "cgroup2")]


def _own_paths() -> dict[str, str]:
    """The grader's cgroup path per v1 controller, and under key ``""`` its v2 path."""
    paths = {}
    try:
        with open("/proc/self/cgroup") as handle:
            for line in handle:
                parts = line.rstrip("\n").split(":", 2)
                if len(parts) != 3:
                    continue
                for controller in parts[1].split(",") if parts[1] else [""]:
                    paths[controller] = parts[2]
    except OSError:
        pass
    return paths


def _read(path: str) -> str:
    with open(path) as handle:
        return handle.read()


def _write(path: str, value: str) -> None:
    with open(path, "w") as handle:
        handle.write(value)


def _keyed(path: str) -> dict[str, int]:
    """A flat keyed file (``memory.events``, ``memory.oom_control``) as a dict."""
    out = {}
    try:
        for line in _read(path).splitlines():
            key, _, value = line.partition(" ")
            if value.strip().isdigit():
                out[key] = int(value)
    except OSError:
        pass
    return out


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _members(folders) -> set[int]:
    """Ids of the processes in the group folders ``folders``."""
    found: set[int] = set()
    for folder in folders:
        try:
            found.update(int(p) for p in _read(os.path.join(folder, "cgroup.procs")).split())
        except (OSError, ValueError):
            continue
    return found


def _empty(folders) -> int:
    """SIGKILL every process of the group folders until none is left (within 5 seconds);
    return how many were killed."""
    for folder in folders:  # cgroup v2 (Linux 5.14): the kernel kills the whole group
        if os.path.exists(os.path.join(folder, "cgroup.kill")):
            try:
                _write(os.path.join(folder, "cgroup.kill"), "1")
            except OSError:
                pass
    return watch.kill_found(lambda: _members(folders), pause=0.01)


def _remove(folders) -> None:
    """Empty the group folders ``folders`` and remove them (retrying while busy)."""
    _empty(folders)
    for folder in reversed(folders):
        for _ in range(200):
            try:
                os.rmdir(folder)
                break
            except FileNotFoundError:
                break
            except OSError:
                time.sleep(0.01)


def _sweep(base: str) -> None:
    """Remove the groups of graders that are gone (``gk-<pid>-...`` with pid dead), killing
    what their jails left running (level none has no pid namespace to end it)."""
    try:
        entries = [e for e in os.scandir(base) if e.name.startswith(PREFIX)]
    except OSError:
        return
    for entry in entries:
        pid = entry.name[len(PREFIX):].split("-", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            _remove([entry.path])


@dataclasses.dataclass(frozen=True)
class Place:
    """Where groups can be made: the cgroup version and a base folder per controller.

    Attributes
    ----------
    version : int
        1 or 2.
    bases : tuple of (str, str)
        ``(controller, folder)`` pairs: ``("memory", ...)`` and, if available,
        ``("pids", ...)`` for v1; a single ``("", ...)`` for v2.
    pids : bool
        Whether the ``pids`` controller is available.
    """

    version: int
    bases: tuple[tuple[str, str], ...]
    pids: bool


def _v2_places() -> list[Place]:
    own = _own_paths().get("", "/")
    places = []
    for point, kind, _ in _mounts():
        if kind != "cgroup2":
            continue
        mine = os.path.join(point, own.lstrip("/")).rstrip("/")
        for base in dict.fromkeys((mine, point.rstrip("/") or "/")):
            try:
                offered = _read(os.path.join(base, "cgroup.controllers")).split()
            except OSError:
                continue
            if "memory" not in offered:
                continue
            wanted = ["memory"] + (["pids"] if "pids" in offered else [])
            try:
                enabled = _read(os.path.join(base, "cgroup.subtree_control")).split()
                missing = [c for c in wanted if c not in enabled]
                if missing:
                    # Refused (EBUSY) for a group holding processes, which is the grader's
                    # own unless it delegates already; allowed at the root.
                    _write(os.path.join(base, "cgroup.subtree_control"),
                           " ".join("+" + c for c in missing))
            except OSError:
                continue
            places.append(Place(2, (("", base),), "pids" in wanted))
    return places


def _v1_places() -> list[Place]:
    own = _own_paths()
    points = {}
    for point, kind, options in _mounts():
        if kind == "cgroup":
            for controller in ("memory", "pids"):
                if controller in options:
                    points.setdefault(controller, point)
    if "memory" not in points:
        return []

    def candidates(controller):
        point = points[controller]
        mine = os.path.join(point, own.get(controller, "/").lstrip("/"))
        return [mine, point] if mine.rstrip("/") != point.rstrip("/") else [point]

    places = []
    for memory in candidates("memory"):
        if "pids" in points:
            for pids in candidates("pids"):
                places.append(Place(1, (("memory", memory), ("pids", pids)), True))
        places.append(Place(1, (("memory", memory),), False))
    return places


class Group:
    """One jail's control group (see the module docstring).

    Parameters
    ----------
    place : Place
        Where to make it (from :func:`detect`).
    memory : int or None
        Total memory of the group's processes, in bytes.
    tasks : int or None
        Tasks (processes and threads) the group may hold at once.

    Attributes
    ----------
    version : int
        1 or 2.
    folders : list of str
        The group's folder in each hierarchy (one for v2).
    """

    def __init__(self, place: Place, memory: int | None, tasks: int | None):
        self.version = place.version
        self.folders: list[str] = []
        name = f"{PREFIX}{os.getpid()}-{secrets.token_hex(6)}"
        try:
            for controller, base in place.bases:
                _sweep(base)
                folder = os.path.join(base, name)
                os.mkdir(folder)
                self.folders.append(folder)
                self._configure(controller, folder, memory, tasks)
            for folder in self.folders:
                path = os.path.join(folder, "cgroup.procs")
                if not os.access(path, os.W_OK):
                    raise PermissionError(errno.EACCES, "cannot join", path)
        except BaseException:
            self.remove()
            raise

    def _configure(self, controller: str, folder: str, memory, tasks) -> None:
        def put(name, value, required=True):
            path = os.path.join(folder, name)
            if not required and not os.path.exists(path):
                return
            try:
                _write(path, str(value))
            except OSError:
                if required:
                    raise
        if self.version == 2:
            if memory is not None:
                put("memory.max", memory)
                put("memory.swap.max", 0, required=False)
                put("memory.oom.group", 1, required=False)
            if tasks is not None and os.path.exists(os.path.join(folder, "pids.max")):
                put("pids.max", tasks)
        elif controller == "memory":
            if memory is not None:
                put("memory.limit_in_bytes", memory)
                put("memory.memsw.limit_in_bytes", memory, required=False)
        elif controller == "pids" and tasks is not None:
            put("pids.max", tasks)

    # -- in the child ------------------------------------------------------------------
    def join(self) -> None:
        """Move the calling process into the group (meant for ``preexec_fn``).

        Raises :class:`OSError` if it cannot (or the group was removed), so that the launch
        fails rather than run unbounded.
        """
        if not self.folders:
            raise OSError(errno.ENOENT, "the control group was removed")
        for folder in self.folders:
            fd = os.open(os.path.join(folder, "cgroup.procs"), os.O_WRONLY)
            try:
                os.write(fd, b"0")
            finally:
                os.close(fd)

    # -- from the grader -----------------------------------------------------------------
    def _file(self, v2: str, v1: str) -> str:
        return os.path.join(self.folders[0], v2 if self.version == 2 else v1)

    def pids(self) -> set[int]:
        """Ids of the processes in the group."""
        return _members(self.folders)

    def memory(self) -> int | None:
        """Memory charged to the group now, in bytes."""
        try:
            return int(_read(self._file("memory.current", "memory.usage_in_bytes")))
        except (OSError, ValueError, IndexError):
            return None

    def peak(self) -> int | None:
        """Most memory charged to the group so far, in bytes (None if not recorded)."""
        try:
            return int(_read(self._file("memory.peak", "memory.max_usage_in_bytes")))
        except (OSError, ValueError, IndexError):
            return None

    def oom_kills(self) -> int:
        """How many processes the kernel killed for the group's memory limit."""
        if not self.folders:
            return 0
        events = _keyed(self._file("memory.events", "memory.oom_control"))
        return max(events.get("oom_kill", 0), events.get("oom_group_kill", 0))

    def kill(self) -> int:
        """SIGKILL every process of the group until it is empty; return how many."""
        return _empty(self.folders)

    def remove(self) -> None:
        """Kill what is left and remove the group's folders (retrying while busy)."""
        _remove(self.folders)
        self.folders = []


def _works(place: Place) -> bool:
    try:
        group = Group(place, 256 * 1024**2, 64)
    except OSError:
        return False
    try:
        done = subprocess.run(["/bin/sh", "-c", "exit 0"], preexec_fn=group.join,
                              stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, timeout=30)
        return done.returncode == 0
    except (OSError, subprocess.SubprocessError):
        return False
    finally:
        group.remove()


@functools.cache
def detect() -> Place | None:
    """The first place where a group can be made and joined (v2 first), or ``None``.

    Probed once per process: a group is made there and a short-lived child moved into it.
    """
    for place in _v2_places() + _v1_places():
        if _works(place):
            return place
    return None
