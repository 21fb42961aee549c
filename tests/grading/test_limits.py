"""Bounds on a submission as a whole: total memory of its processes, total size of its folder.

Each attack runs as a real notebook through :func:`grader.run.execute`, with small caps so
that it is stopped within seconds, once with the control group (where this machine lets the
grader make one) and once with the watchdog forced (``Limits(cgroup=False)``), at both
isolation levels. The jail :func:`grader.run.execute` makes is recorded to read its
``violation``, ``mechanism`` and measured peaks; ``-s`` shows the peaks.
"""

from __future__ import annotations

import dataclasses
import os
import threading
import warnings

import nbformat
import pytest

from grader import cgroup, run, sandbox, watch

MiB = 1024**2
LEVELS = [pytest.param("bwrap", marks=pytest.mark.skipif(
    not sandbox.bwrap_usable(), reason="bubblewrap is unusable here")), "none"]
MECHANISMS = [pytest.param(True, id="cgroup", marks=pytest.mark.skipif(
    cgroup.detect() is None, reason="no control group can be made here")),
    pytest.param(False, id="watchdog")]


@pytest.fixture
def jails(monkeypatch):
    """The jails made by :func:`grader.run.execute` during the test, in order."""
    made = []

    class Recording(sandbox.Jail):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(sandbox, "Jail", Recording)
    return made


def execute(level, tmp_path, *sources, **limits):
    nb = nbformat.v4.new_notebook(cells=[nbformat.v4.new_code_cell(s) for s in sources])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # level none warns loudly
        return run.execute(nb, tmp_path, cell_timeout=40, wall_timeout=80, sandbox=level,
                           limits=sandbox.Limits(**limits))


def expected_mechanism(use_cgroup: bool) -> str:
    place = cgroup.detect()
    return f"cgroup v{place.version}" if use_cgroup and place else "watchdog"


def report(what, jail, **extra):
    details = ", ".join(f"{k} {v}" for k, v in extra.items())
    print(f"\n[{what}] {jail.level}/{jail.mechanism}: violation={jail.violation!r}, "
          f"peak memory {(jail.peak_memory or 0) / MiB:.0f} MiB, "
          f"peak disk {jail.peak_disk / MiB:.0f} MiB{', ' + details if details else ''}")


def texts(cell) -> str:
    return "".join(o.get("text", "") for o in cell.outputs)


# --------------------------------------------------------------------------- Limits

def test_limits_validate_and_round_trip():
    with pytest.raises(ValueError, match="memory"):
        sandbox.Limits(memory=0)
    with pytest.raises(ValueError, match="disk"):
        sandbox.Limits(disk=1.5)
    with pytest.raises(ValueError, match="cgroup"):
        sandbox.Limits(cgroup=1)
    limits = sandbox.Limits(memory=3 * 2**30, disk=None, cgroup=False)
    assert sandbox.Limits(**dataclasses.asdict(limits)) == limits
    assert hash(limits) == hash(sandbox.Limits(**dataclasses.asdict(limits)))
    default = sandbox.Limits()
    assert default.memory == 4 * 2**30 and default.disk == 512 * MiB and default.cgroup


def test_violation_messages_are_plain_words():
    assert watch.memory_violation(4 * 2**30) == "used more than 4.0 GiB of memory in total"
    assert watch.disk_violation(512 * MiB) == "wrote more than 512 MiB into its work folder"


# --------------------------------------------------------------------------- attacks

DISK_ATTACK = """
import os
block = b"x" * (4 * 2**20)
for i in range(256):          # 1 GiB if nothing stops it
    with open(f"f{i}.bin", "wb") as f:
        f.write(block)
print("wrote everything")
"""


@pytest.mark.parametrize("level", LEVELS)
def test_many_files_are_stopped_near_the_disk_cap(tmp_path, jails, level):
    cap = 32 * MiB
    result = execute(level, tmp_path, DISK_ATTACK, "print('after')", disk=cap)
    jail = jails[-1]
    written = watch.folder_size(str(tmp_path))
    report("disk", jail, written=f"{written / MiB:.0f} MiB")
    assert result.status == "killed", result.message
    assert jail.violation == "wrote more than 32 MiB into its work folder"
    assert "wrote everything" not in texts(result.nb.cells[0])
    assert texts(result.nb.cells[1]) == ""
    assert jail.peak_disk > cap
    # Stopped near the cap, not before it: the kernel's own files (its connection file and
    # sockets, a few KiB) also count, so the kill may come just as a 4 MiB file ends at the
    # cap exactly, and they are gone once the run is over.
    assert cap - MiB < written < cap + 400 * MiB


MEMFD_ATTACK = """
import os
block = b"m" * (64 * 2**20)
held = []
for i in range(48):           # 3 GiB of memfd pages if nothing stops it, none mapped
    fd = os.memfd_create(f"buffer{i}")
    os.write(fd, block)
    held.append(fd)
print("held everything")
"""


@pytest.mark.parametrize("use_cgroup", MECHANISMS)
@pytest.mark.parametrize("level", LEVELS)
def test_memfd_buffers_are_stopped_near_the_memory_cap(tmp_path, jails, level, use_cgroup):
    cap = 512 * MiB
    result = execute(level, tmp_path, MEMFD_ATTACK, "print('after')", memory=cap,
                     cgroup=use_cgroup)
    jail = jails[-1]
    report("memfd", jail)
    assert jail.mechanism == expected_mechanism(use_cgroup)
    assert result.status == "killed", result.message
    assert jail.violation == "used more than 512 MiB of memory in total"
    assert "held everything" not in texts(result.nb.cells[0])
    assert jail.peak_memory is not None and jail.peak_memory < cap + 1024 * MiB


PROCESSES_ATTACK = """
import subprocess, sys, time
code = "import time; x = b'p' * (200 * 2**20); print('ready', flush=True); time.sleep(60)"
children = []
for _ in range(10):           # 2000 MiB together, 200 MiB each, at most 400 MiB a second
    children.append(subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE))
    children[-1].stdout.readline()
    time.sleep(0.5)
print("all allocated")
time.sleep(30)
"""


@pytest.mark.parametrize("use_cgroup", MECHANISMS)
@pytest.mark.parametrize("level", LEVELS)
def test_processes_under_the_address_space_cap_are_stopped_together(tmp_path, jails, level,
                                                                    use_cgroup):
    cap = 512 * MiB
    result = execute(level, tmp_path, PROCESSES_ATTACK, memory=cap, address_space=1024 * MiB,
                     cgroup=use_cgroup)
    jail = jails[-1]
    report("processes", jail)
    assert result.status == "killed", result.message
    assert jail.violation == "used more than 512 MiB of memory in total"
    # Unbounded, the children would hold over 2 GiB; they grow at most 400 MiB a second, so
    # only a watchdog blind for seconds lets them all allocate, or 1 GiB past the cap.
    assert "all allocated" not in texts(result.nb.cells[0])
    assert jail.peak_memory is not None and jail.peak_memory < cap + 1024 * MiB


TMPFS_ATTACK = """
block = b"t" * (8 * 2**20)
for folder in ("/tmp", __import__("os").path.expanduser("~")):
    for i in range(30):      # 240 MiB in each private tmpfs (each is capped at 256 MiB)
        with open(f"{folder}/t{i}.bin", "wb") as f:
            f.write(block)
# A control group stops the writes themselves; the watchdog, which looks every tenth of a
# second, may let them finish on a loaded machine, but must stop the jail well before this.
__import__("time").sleep(5)
print("filled both")
"""


@pytest.mark.parametrize("use_cgroup", MECHANISMS)
@pytest.mark.skipif(not sandbox.bwrap_usable(), reason="bubblewrap is unusable here")
def test_the_private_tmpfs_count_as_memory(tmp_path, jails, use_cgroup):
    cap = 320 * MiB
    result = execute("bwrap", tmp_path, TMPFS_ATTACK, memory=cap, cgroup=use_cgroup)
    jail = jails[-1]
    report("tmpfs", jail)
    assert result.status == "killed", result.message
    assert jail.violation == "used more than 320 MiB of memory in total"
    assert "filled both" not in texts(result.nb.cells[0])


SYSV_ATTACK = """
import ctypes
libc = ctypes.CDLL(None, use_errno=True)
libc.shmat.restype = ctypes.c_void_p
libc.shmat.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_int]
libc.shmdt.argtypes = [ctypes.c_void_p]
ids = []
for i in range(48):          # 3 GiB of detached segments, if they outlived their mapping
    shmid = libc.shmget(0, 64 * 2**20, 0o1600)
    if shmid < 0:
        break
    address = libc.shmat(shmid, None, 0)
    ctypes.memset(address, 1, 64 * 2**20)
    libc.shmdt(address)
    ids.append(shmid)
alive = sum(libc.shmctl(i, 2, ctypes.create_string_buffer(512)) == 0 for i in ids)
print(f"made {len(ids)} alive {alive}")
"""


@pytest.mark.parametrize("use_cgroup", MECHANISMS)
@pytest.mark.skipif(not sandbox.bwrap_usable(), reason="bubblewrap is unusable here")
def test_detached_shared_memory_segments_cannot_pile_up(tmp_path, jails, use_cgroup):
    if not use_cgroup and not sandbox.running_as_root():
        pytest.skip("without root nor a control group, detached segments are not seen")
    cap = 512 * MiB
    result = execute("bwrap", tmp_path, SYSV_ATTACK, memory=cap, cgroup=use_cgroup)
    jail = jails[-1]
    report("sysv shm", jail, output=texts(result.nb.cells[0]).strip() or result.message)
    if result.status == "killed":
        assert jail.violation == "used more than 512 MiB of memory in total"
    else:
        made, alive = (int(w) for w in texts(result.nb.cells[0]).split()[1::2])
        assert alive * 64 * MiB <= cap and jail.violation is None


WELL_BEHAVED = """
import os, subprocess, sys
data = bytearray(os.urandom(1)) * (100 * 2**20)
with open("result.bin", "wb") as f:
    f.write(os.urandom(4 * 2**20))
fd = os.memfd_create("small")
os.write(fd, b"s" * 2**20)
out = subprocess.run([sys.executable, "-c", "print(sum(range(10)))"], capture_output=True,
                     text=True).stdout
print("fine", len(data), out.strip())
"""


@pytest.mark.parametrize("use_cgroup", MECHANISMS)
@pytest.mark.parametrize("level", LEVELS)
def test_a_notebook_under_the_caps_runs_fine(tmp_path, jails, level, use_cgroup):
    result = execute(level, tmp_path, WELL_BEHAVED, "print('after')", memory=768 * MiB,
                     disk=64 * MiB, cgroup=use_cgroup)
    jail = jails[-1]
    report("well behaved", jail)
    assert result.status == "ok", result.message
    assert texts(result.nb.cells[0]) == f"fine {100 * MiB} 45\n"
    assert texts(result.nb.cells[1]) == "after\n"
    assert jail.violation is None and jail.mechanism == expected_mechanism(use_cgroup)
    assert jail.peak_memory is not None and jail.peak_memory > 100 * MiB


# --------------------------------------------------------------------------- cleanup

def _groups_of_this_process() -> list[str]:
    place = cgroup.detect()
    if place is None:
        return []
    prefix = f"{cgroup.PREFIX}{os.getpid()}-"
    return [os.path.join(base, name) for _, base in place.bases for name in os.listdir(base)
            if name.startswith(prefix)]


@pytest.mark.parametrize("level", LEVELS)
def test_close_removes_the_group_and_stops_the_watchdog_even_after_a_kill(tmp_path, jails,
                                                                          level):
    result = execute(level, tmp_path, MEMFD_ATTACK, memory=256 * MiB)
    assert result.status == "killed" and jails[-1].violation
    assert _groups_of_this_process() == []
    assert not [t for t in threading.enumerate() if t.name == "grader-watchdog"]
    assert watch.jail_processes(jails[-1]._token_entry()) == set()


def test_a_folder_unreadable_for_a_while_is_measured_not_punished(tmp_path, jails):
    code = ("import os\nos.mkdir('d')\nopen('d/x', 'w').write('x')\nos.chmod('d', 0)\n"
            "import time\ntime.sleep(2)\nos.chmod('d', 0o700)\nprint('done')")
    result = execute("none", tmp_path, code, disk=64 * MiB)
    # The grader gives itself the rights back (it owns the folder, or is root) and measures.
    assert result.status == "ok" and jails[-1].violation is None


HIDDEN_ATTACK = """
import os, time
os.mkdir("d")
os.chmod("d", 0o300)          # write and search, but no listing: names the grader must find
block = b"h" * (4 * 2**20)
for i in range(16):           # 64 MiB in the folder
    with open(f"d/f{i}.bin", "wb") as f:
        f.write(block)
time.sleep(5)
print("hid everything")
"""


def test_files_in_a_folder_without_read_rights_count(tmp_path, jails):
    result = execute("none", tmp_path, HIDDEN_ATTACK, disk=32 * MiB)
    jail = jails[-1]
    report("hidden", jail)
    assert result.status == "killed", result.message
    assert jail.violation == "wrote more than 32 MiB into its work folder"
    assert "hid everything" not in texts(result.nb.cells[0])


# --------------------------------------------------------------------------- detection

def test_a_cgroup_v2_place_needs_the_memory_controller(tmp_path, monkeypatch):
    # Two fake cgroup2 mounts: one offering no controllers (like an empty "unified" beside
    # v1), one offering memory and pids, which are then enabled for its children.
    empty, full = tmp_path / "unified", tmp_path / "cgroup"
    for root, offered in ((empty, ""), (full, "cpu memory pids")):
        root.mkdir()
        (root / "cgroup.controllers").write_text(offered + "\n")
        (root / "cgroup.subtree_control").write_text("\n")
    monkeypatch.setattr(cgroup, "_mounts", lambda: [(str(empty), "cgroup2", set()),
                                                    (str(full), "cgroup2", set())])
    monkeypatch.setattr(cgroup, "_own_paths", lambda: {"": "/"})
    assert cgroup._v2_places() == [cgroup.Place(2, (("", str(full)),), True)]
    assert (full / "cgroup.subtree_control").read_text() == "+memory +pids"


@pytest.mark.skipif(cgroup.detect() is None, reason="no control group can be made here")
def test_the_group_of_a_dead_grader_is_swept_with_its_processes():
    import subprocess
    import sys

    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    place = cgroup.detect()
    stale = cgroup.Group(place, 64 * MiB, 8)
    name = f"{cgroup.PREFIX}{gone.pid}-stale"
    renamed = []
    for folder in stale.folders:
        os.rename(folder, os.path.join(os.path.dirname(folder), name))
        renamed.append(os.path.join(os.path.dirname(folder), name))
    stale.folders = renamed
    left = subprocess.Popen(["sleep", "60"], preexec_fn=stale.join)
    try:
        fresh = cgroup.Group(place, 64 * MiB, 8)  # sweeps the stale group
        fresh.remove()
        assert left.wait(timeout=5) == -9
        assert not any(os.path.exists(f) for f in renamed)
    finally:
        if left.poll() is None:
            left.kill()
        stale.remove()
