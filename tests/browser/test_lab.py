"""Every session notebook in JupyterLab, as a student opens it, in Debian's Chromium.

The README's first command opens ``notebooks/`` in JupyterLab; this test does the same, on a
temporary copy of ``notebooks/`` (one JupyterLab server on 127.0.0.1, a free port, a token, for
the whole module; one Chromium launched by Playwright from /usr/bin/chromium, never a downloaded
browser, with a fresh page per session). For each session it

- opens the notebook, runs *Run > Run All Cells* and waits until every cell has run; no output
  may show an error (a traceback, an stderr output mentioning an error, "Error displaying
  widget");
- at window widths 1280 and 1920, checks every interactive panel (the box of sliders over the
  PNG of a figure, see ``course.widgets``): its figure is shown at most at its natural pixel
  size (CSS width <= the PNG's width: never stretched) and drawn for high-density screens (the
  PNG has about twice the CSS width); the panel, sliders and figure, fits in a 1366x768 window
  (once JupyterLab's menus, toolbars and status bar are counted); no label, readout or status
  text is cut (scrollWidth <= clientWidth); it saves a screenshot of the notebook at that width;
- moves one slider per panel with the keyboard and waits until the panel's image changes;
- saves the notebook, closes it and shuts its kernel down (*File > Close and Shut Down
  Notebook*), opens it again without running anything and checks that every panel shows a
  figure and that no "Error displaying widget" appears.

The widget manager saves the widget state in the notebook on save (*Save Widget State
Automatically*) because the kit's install turns it on, as it does for students: the file
``jupyter-config/cr15-course-kit.json``, installed by ``pip install -e .`` as
``{sys.prefix}/share/jupyter/lab/settings/overrides.d/cr15-course-kit.json``, changes the
setting's default; the test checks that the server reads it (its settings API gives the default
True) and sets nothing itself. JupyterLab runs with a private user settings folder that holds
two settings: the notebook attaches all its cells to the page (``windowingMode: none``) so that
the test can find every panel, and news fetching is off (the network is closed).

Screenshots land in ``browser-screenshots/lab-<name>-<width>.png``; with
``COURSE_KIT_DOCS_IMAGES`` set, a few panels are copied there for the guides. Without Chromium,
Playwright or JupyterLab the tests skip, unless ``COURSE_KIT_REQUIRE_BROWSER=1``.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from browser_support import (digest, docs_images, free_port, local_only, move_slider, poll, require,
                             serving, tail)

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOKS = ROOT / "notebooks"
SESSIONS = sorted(NOTEBOOKS.glob("*.ipynb"))
WIDTHS = (1280, 1920)
HEIGHT = 900
#: The smallest screen a panel must fit on (a common laptop).
SMALL_SCREEN = {"width": 1366, "height": 768}
SERVER_START = 120        # seconds for JupyterLab to answer HTTP
APP_TIMEOUT = 120         # seconds for the notebook and its kernel to be ready
RUN_TIMEOUT = 300         # seconds for Run All (a notebook takes 5-40 s in all)
REDRAW_TIMEOUT = 30       # seconds for an image to change after a slider move
REOPEN_TIMEOUT = 60       # seconds for the reopened notebook to show its figures
#: Panels copied for the guides: (session, panel index, width).
DOCS_PANELS = (("bakery", 0, 1280), ("treatments", 0, 1920))
#: The widget manager's setting that the kit's install turns on, and the file that does it.
WIDGET_PLUGIN = "@jupyter-widgets/jupyterlab-manager:plugin"
KIT_OVERRIDES = Path(sys.prefix) / "share" / "jupyter" / "lab" / "settings" / "overrides.d" / "cr15-course-kit.json"

#: The user settings of the test's JupyterLab (see the module docstring); the widget state is
#: saved by the default that the kit installs, not by a user setting.
LAB_SETTINGS = {
    "@jupyterlab/notebook-extension/tracker.jupyterlab-settings": {"windowingMode": "none"},
    "@jupyterlab/apputils-extension/notification.jupyterlab-settings": {"fetchNews": "false",
                                                                        "checkForUpdates": False},
}


# --------------------------------------------------------------------------- the server

@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """``(base_url, token, folder)`` of one JupyterLab serving a copy of ``notebooks/``."""
    require("jupyterlab")
    home = tmp_path_factory.mktemp("lab")
    folder = home / "notebooks"
    shutil.copytree(NOTEBOOKS, folder)
    settings = home / "settings"
    for name, values in LAB_SETTINGS.items():
        path = settings / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(values), encoding="utf-8")
    token = secrets.token_hex(16)
    port = free_port()
    # as in the Voila test: the kernel must choose matplotlib's inline backend (CI exports
    # MPLBACKEND=Agg); every runtime, settings and workspace file stays in the temporary folder
    env = {k: v for k, v in os.environ.items() if k != "MPLBACKEND"}
    env.update(JUPYTER_RUNTIME_DIR=str(home / "runtime"), JUPYTERLAB_SETTINGS_DIR=str(settings),
               JUPYTERLAB_WORKSPACES_DIR=str(home / "workspaces"), JUPYTER_CONFIG_DIR=str(home / "config"),
               COURSE_CODE="ABCDE-FGHJK")  # a student whose JupyterHub sets their personal code
    command = [sys.executable, "-m", "jupyterlab", "--no-browser", "--ServerApp.ip=127.0.0.1",
               f"--ServerApp.port={port}", "--ServerApp.port_retries=0", f"--IdentityProvider.token={token}",
               f"--ServerApp.root_dir={folder}", "--LabApp.news_url="]
    if hasattr(os, "geteuid") and os.geteuid() == 0:      # containers often run the tests as root
        command.append("--allow-root")
    log_path = home / "lab.log"
    url = f"http://127.0.0.1:{port}"
    assert KIT_OVERRIDES.is_file(), (f"the kit's JupyterLab settings are not installed ({KIT_OVERRIDES} is "
                                     "missing): install the kit with pip install -e '.[test]'")
    with serving("JupyterLab", command, cwd=folder, env=env, log_path=log_path,
                 ready_url=f"{url}/api/status?token={token}", start_timeout=SERVER_START,
                 interval=0.5):
        # the server gives the widget manager the kit's default: the widget state is saved
        with urllib.request.urlopen(f"{url}/lab/api/settings/{WIDGET_PLUGIN}?token={token}", timeout=30) as answer:
            plugin = json.load(answer)
        assert plugin["schema"]["properties"]["saveState"]["default"] is True, (
            f"JupyterLab does not read the kit's default for {WIDGET_PLUGIN} from {KIT_OVERRIDES}: "
            f"saveState defaults to {plugin['schema']['properties']['saveState'].get('default')!r}")
        assert "saveState" not in (plugin.get("raw") or ""), "the test must not set saveState itself"
        yield url, token, folder, log_path


# --------------------------------------------------------------------------- page scripts

#: Where the notebook stands: code cells, how many have run, how many are running or queued.
NOTEBOOK_STATE = """() => {
  const panel = document.querySelector('.jp-NotebookPanel:not(.lm-mod-hidden)');
  if (!panel) return null;
  const prompts = Array.from(panel.querySelectorAll('.jp-CodeCell .jp-InputArea-prompt'))
      .map(p => p.textContent.trim());
  const status = panel.querySelector('.jp-Notebook-ExecutionIndicator');
  return {
    cells: prompts.length,
    done: prompts.filter(p => /^\\[\\d+\\]:$/.test(p)).length,
    busy: prompts.filter(p => p.includes('*')).length,
    kernel: (document.querySelector('.jp-KernelStatus, .jp-Toolbar-kernelStatus') || {}).textContent || '',
    idle: status ? status.getAttribute('data-status') : null,
  };
}"""

#: Whether the notebook's kernel is connected and idle, as the status bar shows it.
KERNEL_IDLE = """() => Array.from(document.querySelectorAll('.jp-StatusBar-TextItem, .jp-StatusBar-Item'))
    .some(item => /\\(ipykernel\\) \\| Idle/.test(item.textContent))"""

#: Every error text in the notebook's outputs.
ERROR_TEXTS = """() => {
  const panel = document.querySelector('.jp-NotebookPanel:not(.lm-mod-hidden)');
  if (!panel) return ['no notebook panel'];
  const found = [];
  const text = panel.innerText;
  for (const needle of ['Traceback (most recent call last)', 'Error displaying widget']) {
    const at = text.indexOf(needle);
    if (at >= 0) found.push(text.slice(Math.max(0, at - 300), at + 700));
  }
  for (const out of panel.querySelectorAll('.jp-OutputArea-output[data-mime-type="application/vnd.jupyter.stderr"]')) {
    const t = out.innerText;
    if (t.includes('Error') || t.includes('Traceback')) found.push('stderr output: ' + t.slice(0, 1500));
  }
  return found;
}"""

#: Mark every panel (the nearest ancestor of a widget image that holds sliders) and measure it.
#: ``chrome`` is the height of the window that is not the notebook's scrolling area.
MEASURE_PANELS = """() => {
  const panel = document.querySelector('.jp-NotebookPanel:not(.lm-mod-hidden)');
  const scroller = panel.querySelector('.jp-WindowedPanel-outer') || panel.querySelector('.jp-Notebook');
  const chrome = window.innerHeight - scroller.getBoundingClientRect().height;
  const chromeWidth = window.innerWidth - scroller.getBoundingClientRect().width;
  return Array.from(panel.querySelectorAll('img.widget-image')).map((img, i) => {
    let box = img.parentElement;
    while (box && !box.querySelector('.widget-slider') && !box.classList.contains('jp-OutputArea-output'))
      box = box.parentElement;
    if (!box || !box.querySelector('.widget-slider')) return null;
    box.setAttribute('data-test-box', String(i));
    img.setAttribute('data-test-image', String(i));
    const rect = box.getBoundingClientRect();
    const area = box.closest('.jp-OutputArea-output').getBoundingClientRect();
    const cut = [];
    for (const el of box.querySelectorAll('.widget-label, .widget-readout, .widget-html-content, .widget-label-basic')) {
      if (el.offsetParent === null) continue;               // not shown
      if (el.scrollWidth > el.clientWidth + 1)
        cut.push(`${el.className}: "${el.textContent.slice(0, 80)}" ${el.scrollWidth} > ${el.clientWidth}`);
    }
    const sliders = box.querySelectorAll('.widget-slider');
    const tracks = Array.from(sliders, s => Math.round((s.querySelector('.slider-container, .widget-slider .noUi-target') ||
                                                           s.lastElementChild).getBoundingClientRect().left));
    const label = sliders[0].querySelector('.widget-label');
    // the box spans the output area; its content is as wide as its widest child
    const shown = Array.from(box.children).filter(c => c.getBoundingClientRect().height > 0);
    const width = Math.max(...shown.map(c => c.getBoundingClientRect().right)) - rect.left;
    return {index: i, sliders: sliders.length, label: label ? label.textContent : '',
            width, height: rect.height, right: rect.right, areaRight: area.right + 1,
            cssWidth: img.getBoundingClientRect().width, naturalWidth: img.naturalWidth,
            loaded: img.complete && img.naturalWidth > 0, tracks, cut, chrome, chromeWidth};
  }).filter(box => box !== null);
}"""

#: After reopening: per widget image whether it shows a picture, and the static PNG outputs.
REOPENED = """() => {
  const panel = document.querySelector('.jp-NotebookPanel:not(.lm-mod-hidden)');
  if (!panel) return null;
  const images = Array.from(panel.querySelectorAll('img.widget-image'));
  return {
    images: images.length,
    shown: images.filter(img => img.complete && img.naturalWidth > 0).length,
    sliders: panel.querySelectorAll('.widget-slider').length,
    loading: panel.innerText.includes('Loading widget...'),
  };
}"""


# --------------------------------------------------------------------------- helpers

def _menu(page, menu: str, item: str) -> None:
    """Click ``menu > item`` in JupyterLab's menu bar."""
    page.locator(".lm-MenuBar-itemLabel", has_text=menu).first.click()
    page.locator(".lm-Menu-itemLabel", has_text=item).first.click()


def _open(page, url: str, token: str, name: str) -> None:
    """Open ``name`` in JupyterLab (its URL, with the workspace reset) and wait for its idle kernel."""
    page.goto(f"{url}/lab/tree/{name}?reset&token={token}", wait_until="load", timeout=APP_TIMEOUT * 1000)

    def ready():
        state = page.evaluate(NOTEBOOK_STATE)
        return state if state and state["cells"] > 0 else None

    assert poll(ready, APP_TIMEOUT, 0.5), f"{name}: JupyterLab did not show the notebook"
    # the kernel is started, connected and idle (the status bar says so)
    assert poll(lambda: page.evaluate(KERNEL_IDLE), APP_TIMEOUT, 0.5), \
        f"{name}: the kernel did not start: {page.evaluate(NOTEBOOK_STATE)}"


def _close_and_shut_down(page, name: str) -> None:
    _menu(page, "File", "Close and Shut Down Notebook")
    dialog = page.locator(".jp-Dialog-button.jp-mod-accept")
    if poll(lambda: dialog.count(), 3, 0.2):
        dialog.first.click()
    assert poll(lambda: not page.locator(".jp-NotebookPanel").count(), 30, 0.3), f"{name}: the notebook did not close"


def _run_all(page, name: str) -> dict:
    _menu(page, "Run", "Run All Cells")

    def finished():
        state = page.evaluate(NOTEBOOK_STATE)
        if page.evaluate(ERROR_TEXTS):
            return state or {"error": True}
        return state if state["done"] == state["cells"] and state["busy"] == 0 and state["idle"] == "idle" else None

    state = poll(finished, RUN_TIMEOUT, 0.5)
    assert state, f"{name}: Run All did not finish within {RUN_TIMEOUT} s: {page.evaluate(NOTEBOOK_STATE)}"
    return state


def _check_panels(page, name: str, width: int) -> list[dict]:
    boxes = page.evaluate(MEASURE_PANELS)
    assert boxes, f"{name} at {width} px: no interactive panel (sliders over a figure image)"
    budget_height = SMALL_SCREEN["height"] - boxes[0]["chrome"]
    problems = []
    for box in boxes:
        what = f"{name} at {width} px, panel of slider {box['label']!r}"
        if not box["loaded"]:
            problems.append(f"{what}: its image is not shown")
            continue
        if box["cssWidth"] > box["naturalWidth"] + 0.5:
            problems.append(f"{what}: the figure is stretched: {box['cssWidth']:.0f} CSS px wide for a "
                            f"{box['naturalWidth']} px image")
        if box["naturalWidth"] < 1.9 * box["cssWidth"]:
            problems.append(f"{what}: the image ({box['naturalWidth']} px) is not drawn for high-density screens "
                            f"(shown {box['cssWidth']:.0f} CSS px wide)")
        if box["height"] > budget_height:
            problems.append(f"{what}: {box['height']:.0f} px tall, more than the {budget_height:.0f} px a "
                            f"{SMALL_SCREEN['width']}x{SMALL_SCREEN['height']} window shows under JupyterLab's bars")
        if box["width"] > SMALL_SCREEN["width"] - box["chromeWidth"] or box["right"] > box["areaRight"]:
            problems.append(f"{what}: {box['width']:.0f} px wide, wider than its output area")
        if len(set(box["tracks"])) > 1:
            problems.append(f"{what}: the slider tracks start at different x positions {box['tracks']}")
        problems += [f"{what}: a text is cut: {cut}" for cut in box["cut"]]
    assert not problems, "\n".join(problems)
    return boxes


#: Scroll the notebook to its top; return the window height that shows all of it.
TO_TOP = """() => {
    const panel = document.querySelector('.jp-NotebookPanel:not(.lm-mod-hidden)');
    const scroller = panel.querySelector('.jp-WindowedPanel-outer') || panel.querySelector('.jp-Notebook');
    scroller.scrollTop = 0;
    return Math.ceil(window.innerHeight - scroller.clientHeight + scroller.scrollHeight) + 20;
}"""


def _panel_screenshot(page, index: int, path: Path) -> None:
    """The panel alone: scrolled into the middle of the notebook's area, then clipped."""
    box = page.locator(f'[data-test-box="{index}"]')
    box.evaluate("el => el.scrollIntoView({block: 'center'})")
    page.wait_for_timeout(400)
    rect = box.evaluate("""el => {
        const r = el.getBoundingClientRect();
        const shown = Array.from(el.children).filter(c => c.getBoundingClientRect().height > 0);
        const right = Math.max(...shown.map(c => c.getBoundingClientRect().right));
        return {x: r.left, y: r.top, width: right - r.left + 8, height: r.height};
    }""")
    page.screenshot(path=str(path), clip=rect)


def _screenshot(page, path: Path, width: int) -> None:
    """The whole notebook: the window is made as tall as the notebook for the shot."""
    height = page.evaluate(TO_TOP)
    page.set_viewport_size({"width": width, "height": int(min(max(height, HEIGHT), 30000))})
    page.wait_for_timeout(500)
    page.evaluate(TO_TOP)
    page.wait_for_timeout(300)
    page.screenshot(path=str(path))
    page.set_viewport_size({"width": width, "height": HEIGHT})
    page.wait_for_timeout(300)


# --------------------------------------------------------------------------- the test

@pytest.mark.parametrize("notebook", SESSIONS, ids=[p.stem for p in SESSIONS])
def test_session_in_jupyterlab(notebook, lab, chromium, screenshot_dir, browser_timings):
    url, token, folder, log_path = lab
    name = notebook.stem
    context = chromium.new_context(viewport={"width": WIDTHS[0], "height": HEIGHT})
    context.route("**/*", local_only)
    page = context.new_page()
    page_errors: list[str] = []
    page.on("pageerror", lambda error: page_errors.append(str(error)))
    console_errors: list[str] = []
    page.on("console", lambda message: console_errors.append(message.text) if message.type == "error" else None)

    def diagnostics() -> str:
        return (f"\nerrors in the notebook: {page.evaluate(ERROR_TEXTS)}\npage errors: {page_errors}"
                f"\nconsole errors: {console_errors[-10:]}\nserver log:\n{tail(log_path, 3000)}")

    timings = {}
    try:
        start = time.monotonic()
        _open(page, url, token, notebook.name)
        timings["open"] = time.monotonic() - start
        start = time.monotonic()
        state = _run_all(page, name)
        timings["run all"] = time.monotonic() - start
        errors = page.evaluate(ERROR_TEXTS)
        assert not errors, f"{name}: errors after Run All:\n" + "\n---\n".join(errors) + diagnostics()

        def all_shown():
            boxes = page.evaluate(MEASURE_PANELS)
            return boxes if boxes and all(b["loaded"] for b in boxes) else None

        assert poll(all_shown, 30, 0.5), f"{name}: the panels' images are not all shown" + diagnostics()
        boxes = []
        for width in WIDTHS:
            page.set_viewport_size({"width": width, "height": HEIGHT})
            page.wait_for_timeout(700)                 # JupyterLab lays the notebook out again
            boxes = _check_panels(page, name, width)
            for session, index, at in DOCS_PANELS:
                if session == name and at == width and index < len(boxes):
                    shot = screenshot_dir / f"lab-{name}-panel-{width}.png"
                    _panel_screenshot(page, boxes[index]["index"], shot)
                    if docs_images():
                        shutil.copy(shot, docs_images() / shot.name)
            _screenshot(page, screenshot_dir / f"lab-{name}-{width}.png", width)
        page.set_viewport_size({"width": WIDTHS[0], "height": HEIGHT})
        page.wait_for_timeout(500)
        boxes = page.evaluate(MEASURE_PANELS)

        start = time.monotonic()
        moves = []
        for box in boxes:
            index = box["index"]
            before = poll(lambda: digest(page, index), 10.0)
            assert before, f"{name}: cannot read the image of the panel of {box['label']!r}" + diagnostics()
            readout = move_slider(page, index)
            changed = poll(lambda: (now := digest(page, index)) is not None and now != before, REDRAW_TIMEOUT, 0.25)
            assert changed, (f"{name}: moving slider {box['label']!r} ({readout}) did not change its figure "
                             f"within {REDRAW_TIMEOUT} s" + diagnostics())
            moves.append(box["label"])
        timings["moves"] = time.monotonic() - start
        errors = page.evaluate(ERROR_TEXTS)
        assert not errors, f"{name}: errors after moving the sliders:\n" + "\n---\n".join(errors) + diagnostics()

        # save, close and shut the kernel down, reopen without running anything
        start = time.monotonic()
        page.keyboard.press("Control+s")
        assert poll(lambda: not page.locator(".jp-mod-dirty").count(), 30, 0.3), f"{name}: the notebook was not saved"
        saved = json.loads((folder / notebook.name).read_text(encoding="utf-8"))
        assert "widgets" in saved.get("metadata", {}), f"{name}: the saved notebook holds no widget state"
        _close_and_shut_down(page, name)
        _open(page, url, token, notebook.name)

        def reopened():
            now = page.evaluate(REOPENED)
            return now if now and now["images"] >= len(boxes) and now["shown"] == now["images"] else None

        now = poll(reopened, REOPEN_TIMEOUT, 0.5)
        errors = page.evaluate(ERROR_TEXTS)
        assert not errors, f"{name}: errors in the reopened notebook:\n" + "\n---\n".join(errors) + diagnostics()
        assert now, (f"{name}: the reopened notebook does not show a figure in each of its {len(boxes)} panels: "
                     f"{page.evaluate(REOPENED)}" + diagnostics())
        timings["save and reopen"] = time.monotonic() - start
        assert not page_errors, f"{name}: page errors: {page_errors}"
        browser_timings.append((f"lab {name}", ", ".join(f"{k} {v:.1f}s" for k, v in timings.items())
                                + f"; {state['cells']} code cells, {len(boxes)} panels"))
        _close_and_shut_down(page, name)          # this session's kernel, before the next one
    finally:
        context.close()
