"""Every student their own variant: parameters drawn per student, from a personal code.

A session may declare *variant parameters* in its metadata (``course.variants``), each a name
and a rule, with the value used when there is no variant::

    "variants": {"p":     {"choices": [0.1, 0.2, 0.3], "default": 0.2},
                 "H":     {"range": [5, 12], "step": 1, "default": 10},
                 "cost":  {"range": [0.5, 1.5], "step": 0.25, "default": 1.0},
                 "seed":  {"draw": "int(rng.integers(1, 10**6))", "default": 2024}}

and one code cell marked ``{"grader": {"variant": true}}`` binding those names to their
defaults (``p, H, cost, seed = 0.2, 10, 1.0, 2024``): the solution runs as it is, and this
cell is the only one the variant changes.

Who gets which variant
----------------------
The instructor keeps a *course secret* (:func:`new_secret`, a file never handed out). Each
student's *personal code* is derived from it and the student's id (the LMS participant id):
:func:`personal_code`, ten letters and digits. A student's variant of a session is drawn from
their code and the session id alone (:func:`variant_of`), by public code: the student's
notebook computes it, and so does the grader, which derives the code from the id. Without
the secret nobody can compute another student's code, hence their variant; a student who
knows their own code learns nothing of the others'. The code reaches the student by the
LMS (a message, a grade-item comment), by JupyterHub (the environment variable
:data:`CODE_VARIABLE`), or inside a personalized notebook (``assign --students``).

In the student's notebook, the variant cell becomes a call of :func:`bind` which finds the
code (given, in :data:`CODE_VARIABLE`, in the file :data:`CODE_FILE` of the notebook's folder,
or asked once and kept there), prints the student's parameters and returns them. When it
finds none (CI, a notebook run without a student) it returns the defaults and says so.

When grading, the variant cell of each submission is replaced by its owner's values (the
owner being the id the submission came in under), so that whatever the student did to that
cell, their notebook runs on their own numbers, and the references are those of the solution
run on the same values (:func:`bind_notebook`). Each parameter is drawn with numpy's PCG64
seeded by a SHA-256 of the code, the session and its name: the same on every machine and
every numpy version that keeps ``Generator.integers`` stable (numpy's policy for its
generators).
"""

from __future__ import annotations

import copy
import hashlib
import hmac
import json
import math
import os
import re
import secrets
from pathlib import Path

#: The environment variable a JupyterHub or an LMS may set to the student's personal code.
CODE_VARIABLE = "COURSE_CODE"
#: The file, next to the notebook, where a code typed once is kept.
CODE_FILE = ".course-code"
#: Cell metadata of the variant cell.
CELL_KEY = "variant"
#: The cell id of the variant cell in the student's notebook.
CELL_ID = "variant"

_ALPHABET = "ABCDEFGHJKMNPQRSTUVWXYZ23456789"   # no I, L, O, 0, 1: easy to read and type
_CODE = re.compile(r"[A-Z2-9]{5}-?[A-Z2-9]{5}")
_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,31}")
RULES = ("choices", "range", "draw")


# --------------------------------------------------------------------------- the secret

def new_secret() -> str:
    """A new course secret (64 hexadecimal characters)."""
    return secrets.token_hex(32)


def read_secret(path) -> str:
    """The course secret kept in ``path`` (``ValueError`` naming the problem)."""
    try:
        text = Path(path).read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read the course secret {path}: {exc}") from None
    if len(text) < 32 or not re.fullmatch(r"[0-9a-f]+", text):
        raise ValueError(f"{path} does not hold a course secret (64 hexadecimal characters, "
                         "as python -m grader variants secret writes)")
    return text


def personal_code(secret: str, student: str) -> str:
    """The personal code of ``student`` (an LMS id) under the course ``secret``: ``ABCDE-FGHJK``."""
    digest = hmac.new(secret.encode(), f"cr15 personal code\0{student}".encode(), "sha256").digest()
    number = int.from_bytes(digest[:16], "big")
    letters = []
    for _ in range(10):
        number, k = divmod(number, len(_ALPHABET))
        letters.append(_ALPHABET[k])
    return "".join(letters[:5]) + "-" + "".join(letters[5:])


def normal_code(code) -> str | None:
    """``code`` as :func:`personal_code` writes it (case, spaces and dash forgiven), or None."""
    if not isinstance(code, str):
        return None
    text = re.sub(r"[\s-]", "", code.upper())
    if not _CODE.fullmatch(text):
        return None
    return text[:5] + "-" + text[5:]


# --------------------------------------------------------------------------- the rules

def _number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _grid(rule: dict, name: str) -> list:
    low, high = rule["range"] if isinstance(rule.get("range"), list) and len(rule["range"]) == 2 \
        else (None, None)
    step = rule.get("step")
    if not (_number(low) and _number(high) and _number(step) and step > 0 and low <= high):
        raise ValueError(f"variant {name}: 'range' must be [low, high] with low <= high and a "
                         "'step' > 0")
    count = int(math.floor((high - low) / step + 1e-9)) + 1
    if count > 10**6:
        raise ValueError(f"variant {name}: more than a million values in the range")
    if all(isinstance(x, int) for x in (low, high, step)):
        return [low + k * step for k in range(count)]
    digits = max(0, -math.floor(math.log10(step))) + 6
    return [round(low + k * step, digits) for k in range(count)]


def check_spec(spec) -> dict:
    """The variant rules of a session's metadata, checked (``ValueError`` naming the problem).

    Returns the rules as given; each default must be a value the rule can give (for a
    ``draw``, of the type of a draw).
    """
    if not isinstance(spec, dict) or not spec:
        raise ValueError("course.variants must map parameter names to rules")
    for name, rule in spec.items():
        if not isinstance(name, str) or not _NAME.fullmatch(name):
            raise ValueError(f"variant name {name!r} must be a short Python identifier")
        if not isinstance(rule, dict):
            raise ValueError(f"variant {name}: the rule must be a dict")
        kinds = [k for k in RULES if k in rule]
        if len(kinds) != 1:
            raise ValueError(f"variant {name}: give exactly one of {', '.join(RULES)}")
        allowed = {kinds[0], "default"} | ({"step"} if kinds[0] == "range" else set())
        unknown = sorted(set(rule) - allowed)
        if unknown:
            raise ValueError(f"variant {name}: unknown keys {unknown}")
        if "default" not in rule:
            raise ValueError(f"variant {name}: needs a 'default' (the value without a variant)")
        default = rule["default"]
        if kinds[0] == "choices":
            choices = rule["choices"]
            if not isinstance(choices, list) or not choices or not all(
                    _number(c) or isinstance(c, str) for c in choices):
                raise ValueError(f"variant {name}: 'choices' must be a list of numbers or strings")
            if default not in choices:
                raise ValueError(f"variant {name}: the default {default!r} is not one of the choices")
        elif kinds[0] == "range":
            grid = _grid(rule, name)
            if not (_number(default) and any(abs(default - v) <= 1e-9 * max(1.0, abs(v))
                                             for v in grid)):
                raise ValueError(f"variant {name}: the default {default!r} is not on the range's grid")
        else:
            if not isinstance(rule["draw"], str):
                raise ValueError(f"variant {name}: 'draw' must be a Python expression of rng")
            try:
                compile(rule["draw"], f"<variant {name}>", "eval")
            except SyntaxError as exc:
                raise ValueError(f"variant {name}: 'draw' does not parse ({exc.msg})") from None
            if not (_number(default) or isinstance(default, str)):
                raise ValueError(f"variant {name}: the default must be a number or a string")
    return spec


def defaults(spec: dict) -> dict:
    """The default value of every parameter."""
    return {name: rule["default"] for name, rule in spec.items()}


def variant_of(code, session_id: str, spec: dict) -> dict:
    """The parameters of the variant of personal code ``code`` in session ``session_id``.

    ``None`` (no code) gives the defaults. Each parameter is drawn by a generator of its own,
    seeded by the code, the session and the parameter's name: adding, removing or reordering
    parameters leaves the others' values unchanged.
    """
    import numpy as np

    code = normal_code(code)
    if code is None:
        return defaults(spec)
    values = {}
    for name, rule in spec.items():
        seed = hashlib.sha256(f"cr15 variant\0{session_id}\0{code}\0{name}".encode()).digest()
        rng = np.random.default_rng(int.from_bytes(seed[:16], "big"))
        if "choices" in rule:
            values[name] = rule["choices"][int(rng.integers(len(rule["choices"])))]
        elif "range" in rule:
            grid = _grid(rule, name)
            values[name] = grid[int(rng.integers(len(grid)))]
        else:
            value = eval(rule["draw"], {"__builtins__": {"int": int, "float": float, "round": round,
                                                         "abs": abs, "min": min, "max": max},
                                        "rng": rng, "np": np, "math": math})
            values[name] = value.item() if hasattr(value, "item") else value
    return values


def assignment(values: dict) -> str:
    """Python source binding each parameter to its value (``p, H = 0.2, 10``)."""
    names = list(values)
    return f"{', '.join(names)} = {', '.join(repr(values[n]) for n in names)}"


# --------------------------------------------------------------------------- notebooks

def is_variant_cell(cell) -> bool:
    meta = cell.get("metadata", {}).get("grader") if isinstance(cell, dict) else None
    return isinstance(meta, dict) and meta.get(CELL_KEY) is True


def bind_notebook(nb, values: dict):
    """A copy of ``nb`` whose variant cell binds ``values`` (by metadata, else the cell id
    :data:`CELL_ID`); a notebook without one is returned as a copy, unchanged."""
    nb = copy.deepcopy(nb)
    for cell in nb.get("cells", []):
        if is_variant_cell(cell) or (isinstance(cell, dict) and cell.get("id") == CELL_ID
                                     and cell.get("cell_type") == "code"):
            cell["source"] = assignment(values) + "  # the variant graded"
            break
    return nb


def code_in(nb) -> str | None:
    """The personal code written in the variant cell of ``nb`` (a personalized notebook), or None."""
    for cell in nb.get("cells", []) if isinstance(nb, dict) else []:
        if is_variant_cell(cell) or (isinstance(cell, dict) and cell.get("id") == CELL_ID):
            source = cell.get("source", "")
            source = "".join(source) if isinstance(source, list) else str(source)
            found = re.search(r"code=['\"]([A-Za-z2-9 -]{10,14})['\"]", source)
            return normal_code(found.group(1)) if found else None
    return None


def student_cell_source(session_id: str, spec: dict, code: str | None = None) -> str:
    """The variant cell of the student's notebook: finds the code and binds the parameters."""
    names = ", ".join(spec)
    given = "" if code is None else f", code={code!r}"
    return ("# Your own parameters: they come from your personal code (your instructor gives it).\n"
            "from grader.variants import bind\n\n"
            f"{names} = bind({session_id!r}, {json.dumps(spec)!r}{given})")


def _find_code(code=None) -> tuple[str | None, str]:
    """The personal code and where it came from."""
    found = normal_code(os.environ.get(CODE_VARIABLE))
    if found:
        return found, f"the environment variable {CODE_VARIABLE}"
    if code is not None and normal_code(code):
        return normal_code(code), "this notebook"
    try:
        kept = normal_code(Path(CODE_FILE).read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError):
        kept = None
    if kept:
        return kept, f"the file {CODE_FILE}"
    try:
        typed = input("Your personal code (from your instructor; leave empty for the default "
                      "parameters): ")
    except Exception:  # no way to ask (a notebook run without a student)
        return None, ""
    typed = normal_code(typed)
    if typed:
        try:
            Path(CODE_FILE).write_text(typed + "\n", encoding="utf-8")
        except OSError:
            pass
        return typed, "what you typed (kept in " + CODE_FILE + ")"
    return None, ""


def bind(session_id: str, spec_json: str, code: str | None = None):
    """The student's parameters, as a tuple in the order of the rules (see the module docstring)."""
    spec = json.loads(spec_json)
    found, where = _find_code(code)
    values = variant_of(found, session_id, spec)
    shown = ", ".join(f"{k} = {v!r}" for k, v in values.items())
    if found is None:
        print(f"No personal code found: the default parameters ({shown}). Your grade uses your "
              f"own: set your code (ask your instructor) and run this cell again.")
    else:
        print(f"Your parameters (code {found}, from {where}): {shown}")
    items = tuple(values.values())
    return items[0] if len(items) == 1 else items


# --------------------------------------------------------------------------- command line

def main_variants(argv: list[str]) -> int:
    """The ``variants`` command; returns the exit status.

    ``python -m grader variants secret --out FILE`` makes a course secret (never over an
    existing file); ``variants codes ROSTER --secret FILE --out CSV`` writes each student's
    personal code (columns id, name, email, code) for the LMS or JupyterHub; ``variants show
    SOURCE --code CODE`` prints the parameters of one code.
    """
    import argparse
    import csv
    import sys

    from grader.cli import usage_error

    parser = argparse.ArgumentParser(prog="python -m grader variants",
                                     description="Per-student variants: the secret and the codes.")
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    make = commands.add_parser("secret", help="make a new course secret")
    make.add_argument("--out", type=Path, required=True)
    codes = commands.add_parser("codes", help="the personal code of every student of a roster")
    codes.add_argument("roster", type=Path)
    codes.add_argument("--secret", type=Path, required=True)
    codes.add_argument("--out", type=Path, required=True)
    show = commands.add_parser("show", help="the parameters of one personal code")
    show.add_argument("source", type=Path, help="the session source")
    show.add_argument("--code", default=None)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:
        return 0 if exc.code == 0 else 2
    try:
        if args.command == "secret":
            if args.out.exists():
                return usage_error(f"{args.out} exists: a new secret would change every "
                                   "student's variant; remove the file first if you mean it")
            args.out.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(args.out, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w") as handle:
                handle.write(new_secret() + "\n")
            print(f"wrote {args.out}: keep it private, and keep it all term")
        elif args.command == "codes":
            from grader.gradebook import read_roster

            secret = read_secret(args.secret)
            rows = read_roster(args.roster)
            with open(args.out, "w", newline="", encoding="utf-8") as handle:
                writer = csv.writer(handle, lineterminator="\n")
                writer.writerow(["id", "name", "email", "code"])
                for row in rows:
                    writer.writerow([row["id"], row["name"], row["email"],
                                     personal_code(secret, row["id"])])
            print(f"wrote {args.out} ({len(rows)} student(s))")
        else:
            from grader.authoring import load_session

            session = load_session(args.source)
            if not session.variants:
                return usage_error(f"{args.source} declares no variants")
            values = variant_of(args.code, session.session_id, session.variants)
            print(", ".join(f"{k} = {v!r}" for k, v in values.items()))
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    return 0
