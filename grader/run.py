"""Execute one notebook in a fresh jailed kernel, with time and output limits.

:func:`execute` runs every code cell of a notebook, in order and whatever the errors, in a
new ipykernel started inside the jail of :mod:`grader.sandbox`. When a session is given it
then runs the extraction cell of :mod:`grader.extract` (with a fresh random nonce) and hands
back that cell's standard output, for :func:`grader.extract.parse_answers` in the grader's
process. Nothing else leaves the kernel.

Limits: each cell has ``cell_timeout`` seconds (it is then interrupted, counts as an error,
and the next cells still run); the whole notebook has ``wall_timeout`` seconds (the kernel is
then killed); outputs are kept up to a cap per cell and in total, and no single kernel
message may exceed :data:`MAX_MESSAGE_BYTES`.

How the jail is plugged into nbclient: ``NotebookClient`` accepts a ready kernel manager
(``km=``). :class:`JailedKernelManager` is an ``AsyncKernelManager`` that uses the ``ipc``
transport in the work folder, a built-in kernel spec (interrupts by message, since a signal
to bubblewrap would not reach the kernel), and its own provisioner,
:class:`JailedProvisioner`, a ``LocalProvisioner`` whose ``launch_kernel`` wraps the command
and the ``Popen`` options with the jail's.
"""

from __future__ import annotations

import asyncio
import copy
import dataclasses
import json
import os
import time
import uuid

import nbformat
import zmq
from jupyter_client.kernelspec import KernelSpec
from jupyter_client.manager import AsyncKernelManager
from jupyter_client.provisioning import LocalProvisioner
from nbclient import NotebookClient
from nbclient.exceptions import DeadKernelError

from grader import sandbox as jail_module

#: Run statuses, from best to worst.
STATUSES = ("ok", "error", "timeout", "killed")
#: Largest kernel message accepted by the grader's sockets (larger ones are dropped).
MAX_MESSAGE_BYTES = 32 * 1024**2
#: Metadata key marking the appended extraction cell.
_EXTRACTION_KEY = "grader_extraction"


@dataclasses.dataclass(frozen=True)
class OutputLimits:
    """Caps on what is kept of a notebook's outputs (sizes of the JSON content, in bytes).

    Attributes
    ----------
    per_cell : int
        Outputs kept per cell; the rest is dropped with a one-line notice.
    total : int
        Outputs kept for the whole notebook.
    answers : int
        Standard output kept of the extraction cell.
    """

    per_cell: int = 100_000
    total: int = 1_000_000
    answers: int = 17_000_000


@dataclasses.dataclass
class RunResult:
    """What :func:`execute` returns.

    Attributes
    ----------
    nb : nbformat.NotebookNode
        The executed copy of the notebook (outputs capped, extraction cell removed).
    status : str
        ``"ok"`` (every cell ran without error), ``"error"`` (some cell raised),
        ``"timeout"`` (a cell was interrupted, or the wall-clock limit killed the kernel) or
        ``"killed"`` (the kernel died or could not start).
    message : str
        Plain-words summary of what went wrong (empty when ok).
    isolation : str
        ``"bwrap"`` or ``"none"``.
    answers_text : str
        Standard output of the extraction cell (empty if it did not run).
    nonce : str
        The nonce framing the answers in ``answers_text``.
    seconds : float
        Wall-clock duration, kernel start-up included.
    """

    nb: object
    status: str
    message: str
    isolation: str
    answers_text: str = ""
    nonce: str = ""
    seconds: float = 0.0


# --------------------------------------------------------------------------- kernel side

class JailedProvisioner(LocalProvisioner):
    """A ``LocalProvisioner`` that launches the kernel inside a :class:`grader.sandbox.Jail`."""

    jail: jail_module.Jail | None = None
    log_path: str | None = None

    async def launch_kernel(self, cmd, **kwargs):
        """Wrap ``cmd`` and the ``Popen`` options with the jail's, then launch."""
        jail = self.jail
        jail.grant(self.parent.connection_file)
        kwargs.update(jail.popen_options())
        log = open(self.log_path, "wb")
        try:
            kwargs["stdout"] = kwargs["stderr"] = log
            return await super().launch_kernel(jail.wrap(cmd), **kwargs)
        finally:
            log.close()


class JailedKernelManager(AsyncKernelManager):
    """An ``AsyncKernelManager`` bound to one jail (ipc transport, built-in kernel spec).

    Parameters
    ----------
    jail : grader.sandbox.Jail
        Where and how the kernel runs.
    log_path : str
        Host file receiving the kernel process's own stdout and stderr (start-up errors).
    """

    def __init__(self, jail: jail_module.Jail, log_path: str, **kwargs):
        super().__init__(transport="ipc", ip=os.path.join(jail.path, "ipc"),
                         connection_file=os.path.join(jail.path, "kernel.json"), **kwargs)
        self._jail = jail
        self._log_path = log_path
        self._spec = KernelSpec(argv=jail.launcher_argv() + ["-f", "{connection_file}"],
                                display_name="Python 3 (graded)", language="python",
                                interrupt_mode="message", env={}, metadata={})
        self.context.setsockopt(zmq.MAXMSGSIZE, MAX_MESSAGE_BYTES)

    @property
    def kernel_spec(self):
        """The built-in spec: the jail's launcher, interrupts by message."""
        return self._spec

    def format_kernel_cmd(self, extra_arguments=None):
        """Fill in the connection file as the jail names it (no symlink resolution)."""
        argv = self._spec.argv + list(extra_arguments or [])
        return [arg.replace("{connection_file}", self.connection_file) for arg in argv]

    async def _async_pre_start_kernel(self, **kwargs):
        self.kernel_id = self.kernel_id or str(uuid.uuid4())
        if self.provisioner is None:
            provisioner = JailedProvisioner(kernel_id=self.kernel_id, kernel_spec=self._spec,
                                            parent=self)
            provisioner.jail = self._jail
            provisioner.log_path = self._log_path
            self.provisioner = provisioner
        return await super()._async_pre_start_kernel(**kwargs)


# --------------------------------------------------------------------------- client side

def _content_size(content) -> int:
    try:
        return len(json.dumps(content, default=str))
    except (TypeError, ValueError):
        return MAX_MESSAGE_BYTES


class CappedNotebookClient(NotebookClient):
    """A ``NotebookClient`` that caps stored outputs and collects the extraction's stdout."""

    def __init__(self, nb, km, output_limits: OutputLimits, extraction_index: int | None, **kw):
        super().__init__(nb, km=km, **kw)
        self._limits = output_limits
        self.extraction_index = extraction_index
        self._per_cell: dict[int, int] = {}
        self._total = 0
        self._truncated: set[int] = set()
        self.answers_chunks: list[str] = []
        self._answers_size = 0
        self.errors: list[tuple[int, str]] = []
        self.timeouts: list[int] = []
        self.current_cell = -1
        self.on_cell_error = self._record_error
        self.on_cell_execute = self._record_start

    def _record_start(self, cell, cell_index):
        self.current_cell = cell_index

    def _record_error(self, cell, cell_index, execute_reply):
        content = execute_reply.get("content", {}) if execute_reply else {}
        if content.get("ename") == "CellTimeoutError":
            self.timeouts.append(cell_index)
        else:
            self.errors.append((cell_index, str(content.get("ename", "error"))[:80]))

    def process_message(self, msg, cell, cell_index):
        """Keep a message only while the caps allow; route the extraction's stdout aside."""
        kind = msg.get("msg_type")
        if kind == "status" or kind == "execute_input":
            return super().process_message(msg, cell, cell_index)
        content = msg.get("content", {})
        if cell_index == self.extraction_index:
            if kind == "stream" and content.get("name") == "stdout":
                text = str(content.get("text", ""))
                room = self._limits.answers - self._answers_size
                if room > 0:
                    self.answers_chunks.append(text[:room])
                    self._answers_size += min(len(text), room)
            return None
        size = _content_size(content)
        used = self._per_cell.get(cell_index, 0)
        if used + size > self._limits.per_cell or self._total + size > self._limits.total:
            if cell_index not in self._truncated and kind in ("stream", "display_data",
                                                              "execute_result", "error"):
                self._truncated.add(cell_index)
                cell.outputs.append(nbformat.v4.new_output(
                    "stream", name="stderr", text="[further output of this cell dropped by the grader]\n"))
            return None
        self._per_cell[cell_index] = used + size
        self._total += size
        return super().process_message(msg, cell, cell_index)


def _extraction_cell(source: str):
    cell = nbformat.v4.new_code_cell(source)
    cell.metadata[_EXTRACTION_KEY] = True
    return cell


def _clean_copy(nb):
    """A copy of ``nb`` with outputs cleared (the submission's stored outputs are not trusted)."""
    nb = copy.deepcopy(nb)
    for cell in nb.cells:
        if cell.get("cell_type") == "code":
            cell["outputs"] = []
            cell["execution_count"] = None
    return nb


def _log_tail(path: str, size: int = 600) -> str:
    try:
        with open(path, "rb") as handle:
            handle.seek(max(0, os.path.getsize(path) - size))
            return handle.read().decode("utf-8", "replace").strip()
    except OSError:
        return ""


def _summary(client: CappedNotebookClient, n_cells: int) -> tuple[str, str]:
    extraction = client.extraction_index
    timeouts = [i for i in client.timeouts if i != extraction]
    errors = [(i, name) for i, name in client.errors if i != extraction]
    if timeouts:
        cells = ", ".join(str(i + 1) for i in timeouts[:5])
        status, message = "timeout", f"cell {cells} of {n_cells} ran out of time and was interrupted"
    elif errors:
        first_index, first_name = errors[0]
        count = len(errors)
        status, message = "error", (f"{count} cell{'s' if count > 1 else ''} raised an error "
                                    f"(first: cell {first_index + 1} of {n_cells}, {first_name})")
    else:
        status, message = "ok", ""
    if extraction is not None and (extraction in client.timeouts
                                   or any(i == extraction for i, _ in client.errors)):
        late = "ran out of time" if extraction in client.timeouts else "failed"
        message = "; ".join(filter(None, [message, f"reading the answers {late}"]))
        status = "error" if status == "ok" else status
    return status, message


async def _execute(client, km, wall_timeout, log_path, n_cells):
    """Run the client under the wall-clock limit; return (status, message)."""
    task = asyncio.ensure_future(client.async_execute())
    try:
        done, _ = await asyncio.wait({task}, timeout=wall_timeout)
        if not done:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            return "timeout", (f"the notebook ran longer than its {wall_timeout:g} s limit and "
                               "was stopped; the questions not yet answered get no points")
        error = task.exception()
        if isinstance(error, DeadKernelError):
            where = client.current_cell
            during = ("while the answers were read" if where == client.extraction_index
                      else f"during cell {where + 1} of {n_cells}")
            return "killed", (f"the kernel died {during} (it crashed, exited, or hit a "
                              "resource limit); the questions not yet answered get no points")
        if error is not None:
            tail = _log_tail(log_path)
            detail = f": {tail.splitlines()[-1]}" if tail else ""
            return "killed", f"the kernel could not run ({type(error).__name__}{detail})"
        return _summary(client, n_cells)
    finally:
        if not task.done():
            task.cancel()
        # nbclient leaves a kernel manager it was given running: stop the client's channels
        # (their heartbeat thread would live on) and kill the kernel here.
        if client.kc is not None:
            client.kc.stop_channels()
            client.kc = None
        try:
            if km.has_kernel:
                await km.shutdown_kernel(now=True)
            else:
                await km.cleanup_resources()
        except Exception:  # the kernel is gone either way; the jail kills what is left
            pass


def execute(nb, workdir, *, session=None, cell_timeout: float = 60,
            wall_timeout: float | None = None, limits: jail_module.Limits | None = None,
            sandbox: str = "auto", output_limits: OutputLimits | None = None,
            startup_timeout: float = 60, call_timeout: float | None = None) -> RunResult:
    """Execute ``nb`` in a fresh jailed kernel whose current folder is ``workdir``.

    Parameters
    ----------
    nb : nbformat.NotebookNode
        A version-4 notebook; it is not modified.
    workdir : path-like
        An existing folder for this run only (the kernel may write there).
    session : grader.authoring.Session, optional
        When given, the extraction cell of this session is appended and its standard output
        returned in ``RunResult.answers_text``.
    cell_timeout : float
        Seconds per cell (the extraction cell included).
    wall_timeout : float, optional
        Seconds for the whole run, kernel start-up included; default ``10 * cell_timeout``.
    limits : grader.sandbox.Limits, optional
        Resource limits of the kernel (defaults of :class:`grader.sandbox.Limits`).
    sandbox : {"auto", "bwrap", "none"}
        Isolation level (see :func:`grader.sandbox.resolve_level`).
    output_limits : OutputLimits, optional
        Caps on the kept outputs.
    startup_timeout : float
        Seconds the kernel has to answer after start.
    call_timeout : float, optional
        Seconds for each hidden call during the extraction; default
        ``min(cell_timeout, grader.extract.DEFAULT_CALL_TIMEOUT)``. The extraction cell has
        ``cell_timeout`` plus this much per question.

    Returns
    -------
    RunResult
    """
    if cell_timeout <= 0:
        raise ValueError(f"cell_timeout must be positive, got {cell_timeout}")
    wall_timeout = 10 * cell_timeout if wall_timeout is None else wall_timeout
    if wall_timeout <= 0:
        raise ValueError(f"wall_timeout must be positive, got {wall_timeout}")
    level = sandbox if sandbox == "bwrap" else jail_module.resolve_level(sandbox)
    limits = limits or jail_module.Limits()
    if limits.cpu_seconds is None:
        limits = dataclasses.replace(limits, cpu_seconds=int(wall_timeout) + 60)
    output_limits = output_limits or OutputLimits()
    started = time.monotonic()
    run_nb = _clean_copy(nb)
    n_cells = len(run_nb.cells)
    nonce, extraction_index, extraction_timeout = "", None, cell_timeout
    if session is not None:
        from grader import extract

        nonce = extract.new_nonce()
        if call_timeout is None:
            call_timeout = min(cell_timeout, extract.DEFAULT_CALL_TIMEOUT)
        source = extract.extraction_source(session, nonce, call_timeout=call_timeout)
        run_nb.cells.append(_extraction_cell(source))
        extraction_index = len(run_nb.cells) - 1
        extraction_timeout = cell_timeout + call_timeout * len(session.questions)
        output_limits = dataclasses.replace(
            output_limits, answers=max(output_limits.answers, extract.DEFAULT_MAX_BYTES + 1024))

    def timeout_of(cell) -> int:
        seconds = extraction_timeout if cell.metadata.get(_EXTRACTION_KEY) else cell_timeout
        return max(1, int(round(seconds)))
    with jail_module.Jail(level, workdir, limits) as jail:
        log_path = os.path.join(os.path.dirname(jail.path), "kernel.log")
        km = JailedKernelManager(jail, log_path)
        client = CappedNotebookClient(
            run_nb, km, output_limits, extraction_index,
            timeout_func=timeout_of, interrupt_on_timeout=True,
            error_on_timeout={"ename": "CellTimeoutError", "traceback": [],
                              "evalue": f"cell interrupted after {cell_timeout:g} s"},
            allow_errors=True, startup_timeout=max(1, int(startup_timeout)),
            shutdown_kernel="immediate", record_timing=False, store_widget_state=False,
            iopub_timeout=2)
        status, message = asyncio.run(_execute(client, km, wall_timeout, log_path, n_cells))
    if extraction_index is not None:
        run_nb.cells.pop(extraction_index)
        if status == "ok" and not client.answers_chunks:
            status, message = "error", "the answers could not be read from the kernel"
    return RunResult(run_nb, status, message, level, "".join(client.answers_chunks), nonce,
                     time.monotonic() - started)

