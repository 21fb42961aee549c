"""Execute one notebook in a fresh jailed kernel, with time and output limits.

:func:`execute` runs every code cell of a notebook, in order and whatever the errors, in a
new ipykernel started inside the jail of :mod:`grader.sandbox` by the launcher of
:mod:`grader.kernel`. When a session is given it then sends the kernel the grader's answers
request (:func:`grader.extract.answers_request`, with a fresh random nonce) and hands back
the reply's answer line, for :func:`grader.extract.parse_answers` in the grader's process.
No cell is appended to the notebook: the request bypasses IPython's cell machinery, so no
hook, input transformer or output wrapper of the notebook sees it. Nothing else leaves the
kernel.

Limits: each cell has ``cell_timeout`` seconds (it is then interrupted, counts as a timeout,
and the next cells still run); the whole notebook has ``wall_timeout`` seconds (the kernel is
then killed); outputs are kept up to a cap per cell and in total while they stream. The
grader's memory stays bounded whatever the kernel prints: its output socket queues at most
:data:`OUTPUT_QUEUE` messages of at most :data:`MAX_OUTPUT_MESSAGE_BYTES` each (larger ones
are dropped), and a reply on the other channels may not exceed :data:`MAX_MESSAGE_BYTES`.

Statuses come from what the grader observed, never from names the notebook chooses: a cell
counts as timed out only when the grader's own clock interrupted it.

Which failures may be the machinery's: a kernel that never answered, died (killed from
outside, or by a limit it hit), or ran out of time may do better on another try, so
:class:`RunResult` carries a ``retry`` flag and a ``failure`` signature (where and how it
failed); :mod:`grader.batch` retries such runs and calls a failure final only when it
repeats.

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
import queue
import subprocess
import time
import uuid

import nbformat
import zmq
from jupyter_client.asynchronous import AsyncKernelClient
from jupyter_client.kernelspec import KernelSpec
from jupyter_client.manager import AsyncKernelManager
from jupyter_client.provisioning import LocalProvisioner
from jupyter_core.utils import ensure_async
from nbclient import NotebookClient
from nbclient.exceptions import DeadKernelError

from grader import sandbox as jail_module

#: Run statuses, from best to worst.
STATUSES = ("ok", "error", "timeout", "killed")
#: Largest kernel message accepted on the shell and control channels (the answers' reply).
MAX_MESSAGE_BYTES = 32 * 1024**2
#: Largest output message accepted (larger ones are dropped; each cell keeps 100 kB anyway).
MAX_OUTPUT_MESSAGE_BYTES = 4 * 1024**2
#: Output messages queued in the grader at most (the kernel's further output is dropped).
OUTPUT_QUEUE = 64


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
        Characters kept of the answers' reply.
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
        The executed copy of the notebook (outputs capped).
    status : str
        ``"ok"`` (every cell ran without error), ``"error"`` (some cell raised),
        ``"timeout"`` (a cell was interrupted, or the wall-clock limit killed the kernel) or
        ``"killed"`` (the kernel died or could not start).
    message : str
        Plain-words summary of what went wrong (empty when ok).
    isolation : str
        ``"bwrap"`` or ``"none"``.
    answers_text : str
        The answer line of the kernel's reply (empty if there was none).
    nonce : str
        The nonce framing the answers in ``answers_text``.
    seconds : float
        Wall-clock duration, kernel start-up included.
    retry : bool
        Whether another run might end otherwise: the kernel never answered, died or ran
        out of time (cell errors are the notebook's own and are not retried).
    failure : str
        Signature of the failure (``""`` when none): how and where it failed, e.g.
        ``"died:cell 3"``, ``"startup"``, ``"timeout:cells 2"``, ``"limit:memory"``. Two
        runs that fail with the same signature failed the same way.
    attributable : bool
        Whether the failure can be the notebook's doing (it ran some of its cells); a
        failure before the first cell ran never is.
    """

    nb: object
    status: str
    message: str
    isolation: str
    answers_text: str = ""
    nonce: str = ""
    seconds: float = 0.0
    retry: bool = False
    failure: str = ""
    attributable: bool = True


# --------------------------------------------------------------------------- kernel side

class JailedProvisioner(LocalProvisioner):
    """A ``LocalProvisioner`` that launches the kernel inside a :class:`grader.sandbox.Jail`."""

    jail: jail_module.Jail | None = None

    async def launch_kernel(self, cmd, **kwargs):
        """Wrap ``cmd`` and the ``Popen`` options with the jail's, then launch.

        The kernel process's own output is discarded: nothing reads it, and a notebook
        writing to its file descriptors 1 and 2 must not fill a file of the host.
        """
        jail = self.jail
        jail.grant(self.parent.connection_file)
        kwargs.update(jail.popen_options())
        kwargs["stdout"] = kwargs["stderr"] = subprocess.DEVNULL
        return await super().launch_kernel(jail.wrap(cmd), **kwargs)


class JailedKernelManager(AsyncKernelManager):
    """An ``AsyncKernelManager`` bound to one jail (ipc transport, built-in kernel spec).

    Parameters
    ----------
    jail : grader.sandbox.Jail
        Where and how the kernel runs.
    """

    def __init__(self, jail: jail_module.Jail, **kwargs):
        super().__init__(transport="ipc", ip=os.path.join(jail.path, "ipc"),
                         connection_file=os.path.join(jail.path, "kernel.json"),
                         client_class="grader.run.CappedKernelClient", **kwargs)
        self._jail = jail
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
            self.provisioner = provisioner
        return await super()._async_pre_start_kernel(**kwargs)


# --------------------------------------------------------------------------- client side

class CappedKernelClient(AsyncKernelClient):
    """A kernel client whose output socket holds little: a flood of output costs bounded memory.

    The output (iopub) socket queues at most :data:`OUTPUT_QUEUE` messages and refuses any
    larger than :data:`MAX_OUTPUT_MESSAGE_BYTES`; what the kernel prints beyond that is
    dropped before it reaches the grader's memory.
    """

    def connect_iopub(self, identity=None):
        """The output socket, created with the caps above (zmq applies them at creation)."""
        options = self.context.sockopts
        saved = dict(options)
        options[zmq.RCVHWM] = OUTPUT_QUEUE
        options[zmq.MAXMSGSIZE] = MAX_OUTPUT_MESSAGE_BYTES
        try:
            return super().connect_iopub(identity)
        finally:
            options.clear()
            options.update(saved)


def _content_size(content) -> int:
    try:
        return len(json.dumps(content, default=str))
    except (TypeError, ValueError):
        return MAX_MESSAGE_BYTES


def _plain_name(name) -> str:
    """An exception class name as the notebook chose it, reduced to identifier characters."""
    cleaned = "".join(c for c in str(name)[:200] if c.isascii() and (c.isalnum() or c in "_."))
    return cleaned[:80] or "an error"


class CappedNotebookClient(NotebookClient):
    """A ``NotebookClient`` that caps stored outputs, observes timeouts, and reads the answers.

    Parameters
    ----------
    nb, km
        As for ``NotebookClient``.
    output_limits : OutputLimits
    request : dict or None
        Content of the answers request sent after the last cell (None: no answers).
    answers_timeout : float
        Seconds the kernel has to reply to the request.
    """

    def __init__(self, nb, km, output_limits: OutputLimits, request: dict | None = None,
                 answers_timeout: float = 60.0, **kw):
        super().__init__(nb, km=km, **kw)
        self._limits = output_limits
        self.request = request
        self.answers_timeout = answers_timeout
        self._per_cell: dict[int, int] = {}
        self._total = 0
        self._truncated: set[int] = set()
        self._full = False
        self.answers_text = ""
        #: "" (not asked), "ok", "timeout" (no reply in time) or "asking".
        self.answers_status = ""
        self.errors: list[tuple[int, str]] = []
        self.timeouts: list[int] = []
        self.current_cell = -1
        self.on_cell_error = self._record_error
        self.on_cell_execute = self._record_start

    def _record_start(self, cell, cell_index):
        self.current_cell = cell_index

    async def _async_handle_timeout(self, timeout, cell=None):
        # The grader's own clock ran out: this, and only this, makes a cell a timeout.
        self.timeouts.append(self.current_cell)
        return await super()._async_handle_timeout(timeout, cell)

    def _record_error(self, cell, cell_index, execute_reply):
        if cell_index in self.timeouts:
            return
        content = execute_reply.get("content", {}) if execute_reply else {}
        self.errors.append((cell_index, _plain_name(content.get("ename", "error"))))

    def process_message(self, msg, cell, cell_index):
        """Keep a message only while the caps allow."""
        kind = msg.get("msg_type")
        if kind == "status" or kind == "execute_input":
            return super().process_message(msg, cell, cell_index)
        if cell_index in self._truncated:
            return None  # once a cap is reached, nothing more (a later small message included)
        size = _content_size(msg.get("content", {}))
        used = self._per_cell.get(cell_index, 0)
        if (self._full or used + size > self._limits.per_cell
                or self._total + size > self._limits.total):
            self._full = self._full or self._total + size > self._limits.total
            if kind in ("stream", "display_data", "execute_result", "error"):
                self._truncated.add(cell_index)
                cell.outputs.append(nbformat.v4.new_output(
                    "stream", name="stderr", text="[further output of this cell dropped by the grader]\n"))
            return None
        self._per_cell[cell_index] = used + size
        self._total += size
        return super().process_message(msg, cell, cell_index)

    async def run_all(self) -> None:
        """Start the kernel, run every cell in order, then ask for the answers."""
        self.reset_execution_trackers()
        async with self.async_setup_kernel():
            msg_id = await ensure_async(self.kc.kernel_info())
            await self.async_wait_for_reply(msg_id)
            for index, cell in enumerate(self.nb.cells):
                await self.async_execute_cell(cell, index,
                                              execution_count=self.code_cells_executed + 1)
            if self.request is not None:
                await self._read_answers()

    async def _read_answers(self) -> None:
        from grader import answers

        kc = self.kc
        self.answers_status = "asking"
        msg = kc.session.msg(answers.REQUEST, self.request)
        kc.shell_channel.send(msg)
        wanted = msg["header"]["msg_id"]
        deadline = time.monotonic() + self.answers_timeout
        interrupted = False
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                if interrupted:
                    self.answers_status = "timeout"
                    return
                # Interrupt the hung call; the answers read so far still come back.
                interrupted = True
                await ensure_async(self.km.interrupt_kernel())
                deadline = time.monotonic() + 5.0
                continue
            try:
                reply = await kc.shell_channel.get_msg(timeout=min(remaining, 1.0))
            except queue.Empty:
                if not await ensure_async(kc.is_alive()):
                    raise DeadKernelError("Kernel died") from None
                continue
            if (reply.get("msg_type") == answers.REPLY
                    and reply.get("parent_header", {}).get("msg_id") == wanted):
                text = reply.get("content", {}).get("text", "")
                self.answers_text = str(text)[:self._limits.answers]
                self.answers_status = "timeout" if interrupted else "ok"
                return


def _clean_copy(nb):
    """A copy of ``nb`` with outputs cleared (the submission's stored outputs are not trusted)."""
    nb = copy.deepcopy(nb)
    for cell in nb.cells:
        if cell.get("cell_type") == "code":
            cell["outputs"] = []
            cell["execution_count"] = None
    return nb


@dataclasses.dataclass
class _Outcome:
    status: str
    message: str
    retry: bool = False
    failure: str = ""
    attributable: bool = True


def _summary(client: CappedNotebookClient, n_cells: int) -> _Outcome:
    """The outcome of a run that finished: timeouts, then errors, then the answers."""
    if client.timeouts:
        cells = ", ".join(str(i + 1) for i in client.timeouts[:5])
        outcome = _Outcome("timeout", f"cell {cells} of {n_cells} ran out of time and was "
                                      "interrupted", True, f"timeout:cells {cells}")
    elif client.errors:
        first_index, first_name = client.errors[0]
        count = len(client.errors)
        outcome = _Outcome("error", f"{count} cell{'s' if count > 1 else ''} raised an error "
                                    f"(first: cell {first_index + 1} of {n_cells}, {first_name})")
    else:
        outcome = _Outcome("ok", "")
    if client.request is not None and client.answers_status != "ok":
        late = ("reading the answers ran out of time" if client.answers_status == "timeout"
                else "the answers could not be read from the kernel")
        outcome.message = "; ".join(filter(None, [outcome.message, late]))
        outcome.status = "error" if outcome.status == "ok" else outcome.status
        if not outcome.retry:
            outcome.retry, outcome.failure = True, f"answers:{client.answers_status or 'none'}"
    return outcome


def _limit_outcome(violation: str) -> _Outcome:
    return _Outcome("killed", f"the submission was stopped: it {violation}; the questions not "
                              "yet answered get no points", True, f"limit:{violation}")


async def _execute(client, km, jail, wall_timeout, n_cells) -> _Outcome:
    """Run the client under the wall-clock limit; return its outcome."""
    task = asyncio.ensure_future(client.run_all())
    try:
        done, _ = await asyncio.wait({task}, timeout=wall_timeout)
        started = client.current_cell >= 0
        violation = jail.violation
        if violation:
            if not done:
                task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            return _limit_outcome(violation)
        if not done:
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)
            return _Outcome("timeout", f"the notebook ran longer than its {wall_timeout:g} s "
                                       "limit and was stopped; the questions not yet answered "
                                       "get no points", True, "timeout:wall", started)
        error = task.exception()
        if isinstance(error, DeadKernelError) and started:
            reading = client.answers_status == "asking"
            where = "answers" if reading else f"cell {client.current_cell + 1}"
            during = "while the answers were read" if reading else f"during {where} of {n_cells}"
            return _Outcome("killed", f"the kernel died {during} (it crashed, exited, or hit a "
                                      "resource limit); the questions not yet answered get no "
                                      "points", True, f"died:{where}")
        if error is not None and started:
            where = ("answers" if client.answers_status == "asking"
                     else f"cell {client.current_cell + 1}")
            return _Outcome("killed", f"the grader lost contact with the kernel during {where} "
                                      f"of {n_cells} ({type(error).__name__}: its messages "
                                      "stopped making sense); the questions not yet answered "
                                      "get no points", True, f"lost:{where}")
        if error is not None:
            kind = "died" if isinstance(error, DeadKernelError) else "could not start"
            return _Outcome("killed", f"the kernel {kind} before the notebook's first cell "
                                      f"({type(error).__name__}); this is not the notebook's "
                                      "doing", True, "startup", False)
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
        When given, the answers of this session are asked for after the last cell and their
        line returned in ``RunResult.answers_text``.
    cell_timeout : float
        Seconds per cell.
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
        Seconds for each hidden call while the answers are read; default
        ``min(cell_timeout, grader.extract.DEFAULT_CALL_TIMEOUT)``. Reading the answers has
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
    nonce, request, answers_timeout = "", None, cell_timeout
    if session is not None:
        from grader import extract

        nonce = extract.new_nonce()
        if call_timeout is None:
            call_timeout = min(cell_timeout, extract.DEFAULT_CALL_TIMEOUT)
        request = extract.answers_request(session, nonce, call_timeout=call_timeout)
        answers_timeout = cell_timeout + call_timeout * len(session.automatic_questions)
    with jail_module.Jail(level, workdir, limits) as jail:
        km = JailedKernelManager(jail)
        client = CappedNotebookClient(
            run_nb, km, output_limits, request, answers_timeout,
            timeout=max(1, int(round(cell_timeout))), interrupt_on_timeout=True,
            error_on_timeout={"ename": "CellTimeoutError", "traceback": [],
                              "evalue": f"cell interrupted after {cell_timeout:g} s"},
            allow_errors=True, startup_timeout=max(1, int(startup_timeout)),
            shutdown_kernel="immediate", record_timing=False, store_widget_state=False,
            iopub_timeout=2)
        outcome = asyncio.run(_execute(client, km, jail, wall_timeout, n_cells))
    # Closing the jail measures once more: a bound crossed after the last look still counts.
    if jail.violation and not outcome.failure.startswith("limit:"):
        outcome = _limit_outcome(jail.violation)
    return RunResult(run_nb, outcome.status, outcome.message, level, client.answers_text, nonce,
                     time.monotonic() - started, outcome.retry, outcome.failure,
                     outcome.attributable)
