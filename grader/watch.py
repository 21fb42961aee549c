"""The jail's watchdog: a grader thread that measures a submission as a whole and kills it.

Every :data:`INTERVAL` seconds (less often when measuring takes long, so that the thread
stays within about a tenth of a core) :class:`Watchdog` measures

the work folder
    its total allocated size (``st_blocks``, hard links counted once, every entry at least
    :data:`ENTRY_COST` bytes so that millions of empty files count too), by a walk that
    never follows symbolic links and stops as soon as the cap is passed, plus the files the
    jail's processes hold open after deleting them (on the same device);
the memory of the jail's processes (only without a control group, see :mod:`grader.cgroup`)
    the sum, over the jail's processes (those carrying the jail's token in their environment
    and their descendants, :class:`Finder`; bubblewrap carries it too, so at level bwrap
    every process of the jail's pid namespace is one of them), of their
    private and shared resident memory (``RssAnon + RssShmem + VmSwap``), plus the size of
    each ``memfd`` or tmpfs file they hold open (once per file), plus the used size of each
    tmpfs mounted in a mount namespace other than the grader's (the jail's private ``/tmp``
    and home folder), once per file system.

and, over a cap, records a plain-words reason and kills every process of the jail. With a
control group the kernel enforces the memory bound itself; the watchdog then only reads the
group's out-of-memory kill count, so that the reason is recorded too.

What polling cannot see (no control group only): System V shared memory segments no process
has attached any more (they live as long as the jail's IPC namespace; when the grader is
root, :meth:`grader.sandbox.Jail.launcher_argv` makes them die with their last attachment),
``memfd`` descriptors parked in a Unix socket's queue, and, at level none, files left closed
in the host's own tmpfs (``/dev/shm``) and a process that both left the kernel's process
tree and erased the token from its environment. A jail may
also overshoot a cap by what it allocates or writes in one interval (measured with small
caps: 10 to 200 MiB past the cap, the most for tmpfs and disk writes at full speed).
File-backed resident pages (libraries, page cache) are not counted: they are shared and
reclaimable.
"""

from __future__ import annotations

import os
import re
import signal
import stat
import threading
import time

#: Seconds between two measurements.
INTERVAL = 0.1
#: Least number of bytes an entry of the work folder counts for (an inode and its name).
ENTRY_COST = 4096


def _gib(size: int) -> str:
    if size >= 1024**3:
        return f"{size / 1024**3:.1f} GiB"
    return f"{size / 1024**2:.0f} MiB"


def memory_violation(limit: int) -> str:
    """The reason recorded when a jail passes its memory bound."""
    return f"used more than {_gib(limit)} of memory in total"


def disk_violation(limit: int) -> str:
    """The reason recorded when a jail passes its work folder bound."""
    return f"wrote more than {_gib(limit)} into its work folder"


# --------------------------------------------------------------------------- processes

def _table() -> dict[int, tuple[int, bytes]]:
    """``pid -> (parent id, start time)`` of every live process visible in ``/proc``.

    Zombies are left out: they hold nothing, cannot be killed again, and have no children.
    """
    table = {}
    for entry in os.scandir("/proc"):
        if entry.name.isdigit():
            try:
                with open(f"/proc/{entry.name}/stat", "rb") as handle:
                    text = handle.read()
                fields = text[text.rindex(b")") + 2:].split()
                if fields[0] not in (b"Z", b"X"):
                    table[int(entry.name)] = (int(fields[1]), fields[19])
            except (OSError, ValueError, IndexError):
                continue
    return table


def _has_entry(pid: int, token_entry: bytes) -> bool:
    try:
        with open(f"/proc/{pid}/environ", "rb") as handle:
            return token_entry in handle.read().split(b"\0")
    except OSError:
        return False


class Finder:
    """Finds a jail's processes again and again, reading each new process's environment once.

    Parameters
    ----------
    token_entry : bytes
        ``NAME=token`` as found in the environment of the jail's processes.

    Notes
    -----
    A process is the jail's if its environment holds the entry or its parent is the jail's
    when it is first seen, whatever its environment: a child started with an empty
    environment, or one that rewrote its own, is found while its parent is. Processes are
    known by id and start time, so a reused id is looked at anew; the grader's own children
    are looked at until found to be the jail's (a child seen between ``fork`` and ``exec``
    still has the grader's environment).
    """

    def __init__(self, token_entry: bytes):
        self._entry = token_entry
        self._known: dict[tuple[int, bytes], bool] = {}

    def __call__(self) -> set[int]:
        """The ids of the jail's live processes."""
        table = _table()
        me = os.getpid()
        # Forgotten: the processes gone, and the grader's children not yet found to be the
        # jail's (one may be between fork and exec, still with the grader's environment).
        known = {key: value for key, value in self._known.items()
                 if table.get(key[0], (None, None))[1] == key[1]
                 and (value or table[key[0]][0] != me)}
        fresh = [pid for pid, (_, start) in table.items() if (pid, start) not in known]
        for pid in fresh:
            known[(pid, table[pid][1])] = pid != me and _has_entry(pid, self._entry)
        jail = {pid for (pid, _), mine in known.items() if mine}
        changed = True
        while changed:  # children first seen with an unknown (fresh) parent
            changed = False
            for pid in fresh:
                if pid not in jail and pid != me and table[pid][0] in jail:
                    jail.add(pid)
                    known[(pid, table[pid][1])] = True
                    changed = True
        self._known = known
        return jail


def jail_processes(token_entry: bytes) -> set[int]:
    """Processes whose environment holds ``token_entry`` (``NAME=token``), and descendants.

    See :class:`Finder`, which this calls once.
    """
    return Finder(token_entry)()


def kill_found(find, pause: float = 0.0, seconds: float = 5.0) -> int:
    """SIGKILL the processes ``find()`` returns until it returns none; return how many.

    ``find`` is a :class:`Finder` (or any callable giving ids); it is called again after
    each round, since a process may fork while being killed, ``pause`` seconds later, for at
    most ``seconds`` in all.
    """
    killed = 0
    deadline = time.monotonic() + seconds
    while True:
        pids = find()
        if not pids:
            break
        for pid in pids:
            try:
                os.kill(pid, signal.SIGKILL)
                killed += 1
            except OSError:
                pass
        if time.monotonic() >= deadline:
            break
        time.sleep(pause)
    return killed


def _unescape(field: str) -> str:
    """A path of ``mountinfo``, whose space, tab, newline and backslash are octal escapes."""
    return re.sub(r"\\([0-7]{3})", lambda m: chr(int(m.group(1), 8)), field)


def mounts(path: str = "/proc/self/mountinfo") -> list[tuple[str, str, str, set[str]]]:
    """``(device, mount point, file system type, super options)`` of each mount listed in a
    ``mountinfo`` file, the device as ``major:minor``.

    Raises
    ------
    OSError
        If the file cannot be read (the process is gone, say).
    """
    with open(path) as handle:
        lines = handle.read().splitlines()
    found = []
    for line in lines:
        left, _, right = line.partition(" - ")
        fields, tail = left.split(), right.split()
        if len(fields) >= 5 and tail:
            options = set(tail[2].split(",")) if len(tail) > 2 else set()
            found.append((fields[2], _unescape(fields[4]), tail[0], options))
    return found


def _tmpfs_devices() -> set[int]:
    """Devices of the tmpfs mounted in the grader's own mount namespace."""
    devices = set()
    try:
        for device, _, kind, _ in mounts():
            if kind == "tmpfs":
                major, minor = device.split(":")
                devices.add(os.makedev(int(major), int(minor)))
    except (OSError, ValueError):
        pass
    return devices


def _status_bytes(pid: int) -> int:
    total = 0
    try:
        with open(f"/proc/{pid}/status", "rb") as handle:
            for line in handle:
                if line.startswith((b"RssAnon:", b"RssShmem:", b"VmSwap:")):
                    total += int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return total


def open_files(pids) -> dict[tuple[int, int], tuple[str, os.stat_result]]:
    """The regular files the processes ``pids`` hold open, once each:
    ``(device, inode) -> (link target, stat result)``."""
    files = {}
    for pid in pids:
        folder = f"/proc/{pid}/fd"
        try:
            names = os.listdir(folder)
        except OSError:
            continue
        for name in names:
            path = f"{folder}/{name}"
            try:
                target = os.readlink(path)
                info = os.stat(path)
            except OSError:
                continue
            if stat.S_ISREG(info.st_mode):
                files[(info.st_dev, info.st_ino)] = (target, info)
    return files


def _private_tmpfs(pids, own_namespace) -> int:
    """Used bytes of the tmpfs mounted in the jail's mount namespaces (once each)."""
    seen_namespaces, seen_devices, total = set(), set(), 0
    for pid in pids:
        try:
            namespace = os.stat(f"/proc/{pid}/ns/mnt").st_ino
            if namespace == own_namespace or namespace in seen_namespaces:
                continue
            table = mounts(f"/proc/{pid}/mountinfo")
        except OSError:  # gone: another process of the namespace may still show it
            continue
        seen_namespaces.add(namespace)
        for device, point, kind, _ in table:
            if kind != "tmpfs" or device in seen_devices:
                continue
            seen_devices.add(device)
            try:
                info = os.statvfs(f"/proc/{pid}/root{point}")
            except OSError:
                continue
            total += (info.f_blocks - info.f_bfree) * info.f_frsize
    return total


def _own_namespace() -> int | None:
    try:
        return os.stat("/proc/self/ns/mnt").st_ino
    except OSError:
        return None


def memory_of(pids, files, own_namespace: int | None) -> int:
    """Memory held by the processes ``pids`` (see the module docstring), in bytes, given
    the files they hold open (:func:`open_files`) and the grader's mount namespace."""
    tmpfs = _tmpfs_devices()
    total = sum(_status_bytes(pid) for pid in pids)
    total += sum(info.st_blocks * 512 for target, info in files.values()
                 if target.startswith("/memfd:") or info.st_dev in tmpfs)
    return total + _private_tmpfs(pids, own_namespace)


# --------------------------------------------------------------------------- disk

class Unreadable(Exception):
    """A folder of the work folder could not be listed, even after a ``chmod``."""


def _scan(path: str):
    try:
        return list(os.scandir(path))
    except PermissionError:
        # The kernel's user may take the rights away from its own folders: give them back.
        try:
            os.chmod(path, 0o700, follow_symlinks=False)
            return list(os.scandir(path))
        except OSError as error:
            raise Unreadable(path) from error
    except FileNotFoundError:
        return []


def folder_size(root: str, cap: int | None = None) -> int:
    """Allocated bytes under ``root`` (see the module docstring); stops once over ``cap``.

    Raises
    ------
    Unreadable
        If a folder cannot be listed.
    """
    total, seen, stack = 0, set(), [root]
    while stack:
        for entry in _scan(stack.pop()):
            try:
                info = entry.stat(follow_symlinks=False)
            except OSError:
                continue
            if info.st_nlink > 1 and not stat.S_ISDIR(info.st_mode):
                if (info.st_dev, info.st_ino) in seen:
                    continue
                seen.add((info.st_dev, info.st_ino))
            total += max(info.st_blocks * 512, ENTRY_COST)
            if stat.S_ISDIR(info.st_mode):
                stack.append(entry.path)
            if cap is not None and total > cap:
                return total
    return total


def deleted_open_files(files, device: int) -> int:
    """Allocated bytes of the deleted files on ``device`` among ``files`` (:func:`open_files`)."""
    return sum(info.st_blocks * 512 for _, info in files.values()
               if info.st_nlink == 0 and info.st_dev == device)


# --------------------------------------------------------------------------- watchdog

class Watchdog(threading.Thread):
    """A daemon thread bounding one jail (see the module docstring).

    Parameters
    ----------
    find : Finder
        Finds the jail's processes (shared with whoever kills them, so that what it learnt
        of them serves there too).
    workdir : str
        The host work folder.
    memory : int or None
        Total memory bound, measured here only if ``group`` is None.
    disk : int or None
        Total size bound of the work folder.
    group : grader.cgroup.Group or None
        The jail's control group, if it has one.
    kill : callable
        ``kill()``: kills every process of the jail (called from this thread or from
        :meth:`check`, with the measuring lock held).

    Attributes
    ----------
    violation : str or None
        The first bound passed, in plain words.
    peak_memory : int or None
        Most memory measured (by the control group when there is one), in bytes.
    peak_disk : int
        Largest size of the work folder measured, in bytes.

    Notes
    -----
    One measurement looks the jail's processes and their open files up once, for both the
    memory and the deleted files of the work folder.
    """

    def __init__(self, find: Finder, workdir: str, memory, disk, group, kill):
        super().__init__(name="grader-watchdog", daemon=True)
        self._find = find
        self._workdir = workdir
        self._memory = memory
        self._disk = disk
        self._group = group
        self._kill = kill
        self._stop_event = threading.Event()
        self._lock = threading.Lock()
        self.violation: str | None = None
        self.peak_memory: int | None = None
        self.peak_disk = 0
        self._namespace = _own_namespace()
        try:
            self._device = os.stat(workdir).st_dev
        except OSError:
            self._device = None

    def _record(self, violation: str) -> None:
        self.violation = self.violation or violation

    def _check_memory(self):
        """Measure the memory once; return the open files of the jail's processes if this
        looked them up (for :meth:`_check_disk`), else None."""
        if self._group is not None:
            if self._memory is not None and self._group.oom_kills():
                self._record(memory_violation(self._memory))
            peak = self._group.peak() or self._group.memory()
            if peak is not None:
                self.peak_memory = max(self.peak_memory or 0, peak)
            return None
        if self._memory is None:
            return None
        pids = self._find()
        files = open_files(pids)
        used = memory_of(pids, files, self._namespace)
        self.peak_memory = max(self.peak_memory or 0, used)
        if used > self._memory:
            self._record(memory_violation(self._memory))
        return files

    def _check_disk(self, files=None) -> None:
        """Measure the work folder once (``files``: the jail's open files, if looked up)."""
        try:
            size = folder_size(self._workdir, self._disk)
            if size <= self._disk and self._device is not None:
                if files is None:
                    pids = self._group.pids() if self._group is not None else self._find()
                    files = open_files(pids)
                size += deleted_open_files(files, self._device)
        except Unreadable:
            self._record("made part of its work folder unreadable to the grader")
            return
        self.peak_disk = max(self.peak_disk, size)
        if size > self._disk:
            self._record(disk_violation(self._disk))

    def _disk_due(self) -> bool:
        return self._disk is not None and self.violation is None

    def check(self) -> str | None:
        """Measure memory and work folder once; return the first bound passed, or None.

        Over a bound, the jail is killed (again, if it was already).
        """
        with self._lock:
            files = self._check_memory()
            if self._disk_due():
                self._check_disk(files)
            return self._act()

    def _act(self) -> str | None:
        if self.violation is not None:
            self._kill()
        return self.violation

    def run(self) -> None:
        """Measure every :data:`INTERVAL` seconds until stopped or a bound is passed.

        Memory and work folder are measured on their own schedules, each less often when
        measuring it is slow (a walk of many files does not delay the memory check).
        """
        next_disk = 0.0
        while not self._stop_event.is_set():
            started = time.monotonic()
            spent = None
            try:
                with self._lock:
                    files = self._check_memory()
                    spent = time.monotonic() - started
                    if self._disk_due() and started >= next_disk:
                        self._check_disk(files)
                        walked = time.monotonic() - started - spent
                        next_disk = started + spent + max(INTERVAL, 10 * walked)
                    if self._act() is not None:
                        return
            except Exception:  # a failed measurement must not end the watch
                pass
            if spent is None:
                spent = time.monotonic() - started
            self._stop_event.wait(max(INTERVAL, 10 * spent))  # about a tenth of a core

    def stop(self) -> None:
        """Ask the thread to end and wait for it."""
        self._stop_event.set()
        if self.is_alive() and threading.current_thread() is not self:
            self.join(timeout=10)
