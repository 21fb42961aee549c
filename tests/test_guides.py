"""The guides say what works: every command in them runs, in order, in a fresh copy of the kit.

Each guide of ``docs/`` listed in :data:`GUIDES` is read for its fenced ``bash`` blocks; each
line of such a block is one command. The commands run one after the other, from the root of a
fresh copy of the kit, in a fresh virtual environment that sees the installed packages (so
``pip install -e .`` installs the copy without touching the environment of the tests, and
downloads nothing the tests' environment already has). A command ending with ``&`` is started
in the background and stopped at the end, as it would be by closing its terminal; ``jupyter
lab`` is started, asked for a notebook over HTTP, then stopped. A command started in the
background must still be running when the guide ends (a scheduler that could not start fails
the test with its own error). Dask's port 8786 is replaced by a free port, so that two runs of
the tests on one machine never share a Dask scheduler, whose workers would run the other run's
copy of the kit.

The other fenced blocks are examples of code or metadata, not commands: their language must be
one of :data:`EXAMPLE_LANGUAGES`, so that an unmarked block cannot hide an untested command.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: The guides whose commands are run.
GUIDES = ("docs/students.md", "docs/instructors.md")
#: Languages of the fenced blocks that are examples, not commands.
EXAMPLE_LANGUAGES = {"python", "json", "text"}
#: Seconds any one command may take.
COMMAND_TIMEOUT = 600
_FENCE = re.compile(r"^```(\S*)\s*$")
_IMAGE = re.compile(r"!\[[^\]]*\]\(([^)\s]+)\)")
_SERVER_URL = re.compile(r"(http://(?:127\.0\.0\.1|localhost):(\d+)/\S*token=(\w+))")
#: Dask's usual scheduler port, used by the instructors' guide; each run of a guide takes a free
#: port instead (see the module docstring).
_DASK_PORT = re.compile(r"\b8786\b")


def fenced_blocks(text: str) -> list[tuple[str, list[str]]]:
    """The fenced blocks of a markdown text, as (language, lines)."""
    blocks, language, lines = [], None, []
    for line in text.splitlines():
        match = _FENCE.match(line)
        if language is None and match:
            language, lines = match.group(1), []
        elif language is not None and line.strip() == "```":
            blocks.append((language, lines))
            language = None
        elif language is not None:
            lines.append(line)
    if language is not None:
        raise ValueError("a fenced block is not closed")
    return blocks


def guide_commands(text: str) -> list[str]:
    """The commands of a guide: the non-blank lines of its ``bash`` blocks, in order."""
    commands = []
    for language, lines in fenced_blocks(text):
        if language == "bash":
            commands += [line.strip() for line in lines if line.strip() and not line.lstrip().startswith("#")]
    return commands


def test_fenced_blocks_are_commands_or_marked_examples():
    for guide in GUIDES:
        for language, lines in fenced_blocks((ROOT / guide).read_text(encoding="utf-8")):
            assert language == "bash" or language in EXAMPLE_LANGUAGES, (
                f"{guide}: a fenced block marked {language!r} ({lines[:1]}) is neither a bash "
                f"block, whose commands the tests run, nor an example ({sorted(EXAMPLE_LANGUAGES)})")


def test_fence_parser_reads_blocks_in_order():
    text = "a\n```bash\npip install x\n\n# note\nls\n```\n```json\n{}\n```\n```bash\ncat f &\n```\n"
    assert fenced_blocks(text) == [("bash", ["pip install x", "", "# note", "ls"]), ("json", ["{}"]),
                                   ("bash", ["cat f &"])]
    assert guide_commands(text) == ["pip install x", "ls", "cat f &"]
    with pytest.raises(ValueError, match="not closed"):
        fenced_blocks("```bash\nls\n")


def test_readme_links_both_guides_and_their_images_exist():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    for guide in GUIDES:
        assert f"]({guide})" in readme, f"README.md does not link {guide}"
        text = (ROOT / guide).read_text(encoding="utf-8")
        for target in _IMAGE.findall(text):
            image = (ROOT / guide).parent / target
            assert image.is_file(), f"{guide} shows {target}, which does not exist"
            assert image.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f"{target} is not a PNG image"
    shown = {target for guide in GUIDES for target in _IMAGE.findall((ROOT / guide).read_text())}
    assert {"images/widget.png", "images/feedback.png"} <= shown


# --------------------------------------------------------------------------- running them

def _kit_files() -> list[Path]:
    """The files of the kit: those git tracks (and new ones it does not ignore), else a walk."""
    try:
        listed = subprocess.run(["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
                                cwd=ROOT, capture_output=True, check=True).stdout
        files = [Path(name) for name in listed.decode().split("\0") if name]
        return [f for f in files if (ROOT / f).is_file()]
    except (OSError, subprocess.CalledProcessError):
        skip = {".git", "__pycache__", ".grader-cache", ".pytest_cache", ".hypothesis"}
        return [p.relative_to(ROOT) for p in ROOT.rglob("*")
                if p.is_file() and not skip & set(p.relative_to(ROOT).parts)
                and not any(part.endswith(".egg-info") for part in p.parts)]


def fresh_kit(folder: Path) -> tuple[Path, dict]:
    """Copy the kit into ``folder/kit`` and make a virtual environment; return (kit, env)."""
    kit = folder / "kit"
    for name in _kit_files():
        (kit / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / name, kit / name)
    venv = folder / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env.update(PATH=f"{venv / 'bin'}{os.pathsep}{env.get('PATH', '')}", VIRTUAL_ENV=str(venv),
               BROWSER="true",  # a server's "open a browser" does nothing
               PIP_DISABLE_PIP_VERSION_CHECK="1", MPLBACKEND="Agg")
    return kit, env


class GuideRun:
    """Runs a guide's commands in a folder, keeping its background processes until ``close``."""

    def __init__(self, kit: Path, env: dict):
        self.kit, self.env, self.background, self.detached = kit, env, [], []

    def _start(self, command: str, name: str):
        log = open(self.kit.parent / f"{name}.log", "w+")
        process = subprocess.Popen(["bash", "-c", command], cwd=self.kit, env=self.env,
                                   stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.background.append((process, log))
        return process, log

    def run(self, command: str) -> None:
        if command.endswith("&"):
            self.detached.append(
                (command, *self._start(command[:-1].strip(), f"background-{len(self.background)}")))
        elif command.startswith("jupyter lab"):
            self._jupyter_lab(command)
        else:
            done = subprocess.run(["bash", "-c", command], cwd=self.kit, env=self.env,
                                  capture_output=True, text=True, timeout=COMMAND_TIMEOUT)
            assert done.returncode == 0, (f"`{command}` exited with {done.returncode}:\n"
                                          f"{done.stdout[-3000:]}\n{done.stderr[-3000:]}")

    def _jupyter_lab(self, command: str, wait: float = 120) -> None:
        """Start JupyterLab, fetch a session notebook through its API, stop it."""
        options = " --no-browser --ServerApp.ip=127.0.0.1"
        if os.geteuid() == 0:  # CI machines run as root, which JupyterLab refuses by default
            options += " --allow-root"
        process, log = self._start(command + options, "jupyter-lab")
        deadline, url = time.monotonic() + wait, None
        while url is None and time.monotonic() < deadline and process.poll() is None:
            time.sleep(0.5)
            log.seek(0)
            url = _SERVER_URL.search(log.read())
        log.seek(0)
        assert url is not None, f"`{command}` did not start a server:\n{log.read()[-3000:]}"
        port, token = url.group(2), url.group(3)
        api = f"http://127.0.0.1:{port}/api/contents/bakery.ipynb?token={token}"
        with urllib.request.urlopen(api, timeout=30) as answer:
            model = json.load(answer)
        assert model["type"] == "notebook" and model["content"]["cells"]
        self._stop(process)

    @staticmethod
    def _stop(process) -> None:
        if process.poll() is None:
            os.killpg(process.pid, signal.SIGTERM)
            try:
                process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(process.pid, signal.SIGKILL)
                process.wait()

    def check_background(self) -> None:
        """Fail if a command started in the background has already exited (it failed)."""
        for command, process, log in self.detached:
            if process.poll() is not None:
                log.seek(0)
                raise AssertionError(f"`{command}` exited with {process.returncode} before the end "
                                     f"of the guide:\n{log.read()[-3000:]}")

    def close(self) -> None:
        for process, log in self.background:
            self._stop(process)
            log.close()


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _run_guide(guide: str, folder: Path) -> Path:
    kit, env = fresh_kit(folder)
    runner = GuideRun(kit, env)
    port = str(_free_port())
    try:
        for command in guide_commands((ROOT / guide).read_text(encoding="utf-8")):
            assert not command.startswith(("cd ", "source ", "export ")), (
                f"{guide}: `{command}` would change the state of the shell, which each command "
                "of the tests starts afresh")
            runner.run(_DASK_PORT.sub(port, command))
        runner.check_background()
    finally:
        runner.close()
    return kit


def test_students_guide_commands(tmp_path):
    kit = _run_guide("docs/students.md", tmp_path)
    where = subprocess.run([str(tmp_path / "venv" / "bin" / "python"), "-c",
                            "import course; print(course.__file__)"], cwd=tmp_path,
                           capture_output=True, text=True, check=True).stdout
    assert Path(where.strip()).resolve().is_relative_to(kit.resolve()), where


def test_instructors_guide_commands(tmp_path):
    kit = _run_guide("docs/instructors.md", tmp_path)
    local = (kit / "graded/H01/grades.csv").read_text()
    rows = {line.split(",")[0]: line.split(",") for line in local.splitlines()[1:]}
    header = local.splitlines()[0].split(",")
    total, top = header.index("total"), header.index("max")
    assert rows["alice"][total] == rows["alice"][top], local      # the solution: full marks
    assert float(rows["bob"][total]) == 0, local                  # the untouched notebook: none
    assert (kit / "graded/H01/feedback/alice.html").is_file()
    assert (kit / "graded/H01-cluster/grades.csv").read_text() == local
    # The question graded by hand: imported from the filled sheet, kept by the rerun.
    essays = {line.split(",")[0]: line.split(",") for line in
              (kit / "graded/H98/grades.csv").read_text().splitlines()}
    q2 = essays["student"].index("q2")
    assert (essays["alice"][q2], essays["bob"][q2]) == ("3", "0"), essays
    assert "clear and complete" in (kit / "graded/H98/feedback/alice.html").read_text()
    assert (kit / "graded/H98/review/q2.html").is_file()
    # Late work: copied today, due 2026-01-01, 10% a day capped at 50%: half of H98's 7 points.
    late = {line.split(",")[0]: line.split(",") for line in
            (kit / "graded/H98-late/grades.csv").read_text().splitlines()}
    assert late["alice"][late["student"].index("penalty")] == "3.5", late
    # Variants: each personalized notebook, graded with the secret, gets full marks.
    shop = (kit / "graded/H97/grades.csv").read_text().splitlines()
    assert [line.split(",")[4] for line in shop[1:]] == ["6", "6"], shop
    assert "Graded on your own parameters" in (kit / "graded/H97/feedback/1001.html").read_text()
    code = next(line.split(",")[3] for line in (kit / "codes.csv").read_text().splitlines()
                if line.startswith("1001,"))
    assert f"code={code!r}" in (kit / "personal/H97/1001.ipynb").read_text()


def test_ci_runs_the_readme_test_command_in_a_fresh_environment():
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    commands = [line for language, lines in fenced_blocks(readme) if language == "bash"
                for line in lines if line.strip()]
    assert len(commands) == 2, commands  # open the notebooks; run the tests
    test_command = next(c for c in commands if c.endswith("pytest"))
    assert test_command.startswith("python3 -m venv .venv && . .venv/bin/activate && ")
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    assert ci[-1] == test_command
    assert any(line.startswith("rm -rf .venv") for line in ci)
