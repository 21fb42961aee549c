"""Read one submission into a clean notebook, or say why not; finding them is :mod:`grader.finding`.

Layout: a submissions folder holds ``<student>.ipynb`` files, or ``<student>/`` folders with
exactly one notebook each; :func:`find_submissions`, :func:`file_key`, :func:`display_name`,
:class:`Submission` and the folder and key limits live in :mod:`grader.finding` and are
importable from here too.

What is guaranteed
------------------
:func:`read_submission` never raises and never blocks, whatever the file: every failure,
including ``RecursionError`` and ``MemoryError``, becomes an :class:`Intake` whose ``error``
says in plain words what is wrong, and the batch records an ``invalid`` row and goes on.
Checked, in order: the path is a regular file (``lstat``; symbolic links, named pipes,
devices and folders are refused, and it is opened with ``O_NOFOLLOW | O_NONBLOCK`` and
checked again with ``fstat``); it is at most ``max_bytes`` (:data:`MAX_BYTES` by default);
it is UTF-8 (a byte-order mark is tolerated); it is JSON (``NaN`` and ``Infinity`` are not);
it looks like a notebook (``nbformat`` 3 is upgraded to 4; 1, 2 and unknown majors are
refused); it has at most :data:`MAX_CELLS` cells, checked on the decoded JSON before any
``nbformat`` object is built; its cells are objects with a string ``cell_type`` and a text
``source``.

The notebook returned is rebuilt from scratch and passes ``nbformat.validate``: only the
notebook metadata and the type, id, source and metadata of each cell are kept (outputs,
attachments and every other field are dropped; a cell type other than code and markdown
becomes raw); an invalid or duplicate cell id is replaced by ``cell-<n>``; metadata nested deeper
than :data:`MAX_METADATA_DEPTH` levels, or beyond :data:`MAX_METADATA_ITEMS` values in all,
is dropped; cell metadata keys starting with ``grader_`` (reserved for the grader's own
marks) are dropped; ``tags`` that are not a list of strings are repaired (``"exam"`` gives
``["exam"]``) or dropped; any other metadata entry that the nbformat schema refuses is
dropped. Strings with lone surrogates get ``U+FFFD`` instead, so every string encodes as
UTF-8, and numbers too large for a float (``1e400``) become ``null``, so the notebook is
plain JSON. Each repair is told in the intake's ``note`` (cleaned text).

Cost: reading is linear in the file size and bounded by :data:`MAX_BYTES` (20 MB) and
:data:`MAX_CELLS` (2,000 cells; a notebook of the course has well under 200, and a
notebook of 100,000 empty cells, which used to cost about 21 s, is refused after the JSON
decoding alone, in about 0.7 s). Measured on a loaded 2-core machine: a 19 MB notebook
(large image outputs) is read in about 0.15 s, one of 2,000 cells in about 0.2 s, one of
2,000 cells that all hold invalid metadata in about 0.6 s; :func:`file_digest` of a 10 MB
file takes about 0.02 s. :func:`file_digest` hashes a file without parsing it, for a batch
that only needs to know whether a submission changed.

Another session's notebook: when ``metadata.course.session`` names a different session,
the notebook is refused (``invalid``), since grading it against the wrong answers would only
produce a confusing zero. A notebook without that metadata (a fresh notebook, or one whose
metadata an editor dropped) is graded anyway: answers are found by name, so the work of a
student whose tool lost the metadata still counts; the row's message notes it.
"""

from __future__ import annotations

import dataclasses
import errno
import functools
import hashlib
import json
import math
import os
import re
import stat
import warnings
from pathlib import Path

import nbformat

from grader.finding import (
    MAX_FOLDER_DEPTH, MAX_FOLDER_ENTRIES, MAX_KEY_BYTES, Submission, display_name, file_key,
    find_submissions)
from grader.text import clean_text, encodable

__all__ = [  # the names of grader.finding are re-exported: grader.intake offers them all
    "MAX_BYTES", "MAX_CELLS", "MAX_FOLDER_DEPTH", "MAX_FOLDER_ENTRIES", "MAX_KEY_BYTES",
    "MAX_METADATA_DEPTH", "MAX_METADATA_ITEMS", "Intake", "Submission", "display_name",
    "file_digest", "file_key", "find_submissions", "megabytes", "read_capped", "read_submission"]

#: Default size cap of one submission file, in bytes.
MAX_BYTES = 20 * 1024**2
#: Most cells a submission may have (the course's notebooks have well under 200).
MAX_CELLS = 2_000
#: Deepest nesting of metadata kept (levels below the metadata object).
MAX_METADATA_DEPTH = 32
#: Most metadata values (of the notebook and all its cells together) kept.
MAX_METADATA_ITEMS = 100_000

_CELL_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")
_RESERVED_PREFIX = "grader_"
_CELL_KINDS = ("code", "markdown", "raw")


@dataclasses.dataclass(frozen=True)
class Intake:
    """The result of reading a submission.

    Attributes
    ----------
    nb : nbformat.NotebookNode or None
        A version-4 notebook with outputs cleared that passes ``nbformat.validate``, or
        ``None`` if unusable.
    error : str
        Why it is unusable ("" when ``nb`` is set).
    note : str
        Something worth telling although the notebook is graded (e.g. no session metadata,
        repaired metadata).
    digest : str
        SHA-256 (hex) of the file's bytes ("" if they could not be read).
    """

    nb: object
    error: str = ""
    note: str = ""
    digest: str = ""


# --------------------------------------------------------------------------- reading bytes

def megabytes(size: int) -> str:
    return f"{size / 1024**2:.1f} MB"


def _too_big(size: int | None, max_bytes: int) -> str:
    shown = f"{megabytes(size)}, " if size is not None else ""
    return (f"the file is {shown}over the {megabytes(max_bytes)} limit (clear the outputs "
            "before submitting)")


def _kind(mode: int) -> str:
    for test, word in ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a named pipe"),
                       (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a device"),
                       (stat.S_ISBLK, "a device")):
        if test(mode):
            return word
    return "not a regular file"


def _unreadable(exc: BaseException) -> str:
    why = exc.strerror if isinstance(exc, OSError) and exc.strerror else type(exc).__name__
    return f"the file cannot be read ({why})"


_LINK = "the submission is a symbolic link, not a notebook file"


def read_capped(path, max_bytes: int) -> tuple[bytes | None, str]:
    """The bytes of the regular file ``path`` (at most ``max_bytes``), or ``None`` and why not.

    Never blocks: the type is checked with ``lstat`` before opening, the file is opened
    with ``O_NOFOLLOW | O_NONBLOCK`` and its type and size are checked with ``fstat`` (it
    could have been replaced in between); at most ``max_bytes + 1`` bytes are read.
    """
    try:
        info = os.lstat(path)
    except (OSError, ValueError) as exc:
        return None, _unreadable(exc)
    if stat.S_ISLNK(info.st_mode):
        return None, _LINK
    if not stat.S_ISREG(info.st_mode):
        return None, f"the submission is not a regular file ({_kind(info.st_mode)})"
    flags = (os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOFOLLOW", 0)
             | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_CLOEXEC", 0))
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        return None, _LINK if exc.errno == errno.ELOOP else _unreadable(exc)
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            return None, f"the submission is not a regular file ({_kind(info.st_mode)})"
        if info.st_size > max_bytes:
            return None, _too_big(info.st_size, max_bytes)
        chunks, total = [], 0
        while total <= max_bytes:
            chunk = os.read(fd, max_bytes + 1 - total)
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
        if total > max_bytes:
            return None, _too_big(None, max_bytes)
        return b"".join(chunks), ""
    except OSError as exc:
        return None, _unreadable(exc)
    finally:
        os.close(fd)


def file_digest(path, max_bytes: int = MAX_BYTES) -> tuple[str, str]:
    """SHA-256 of a submission file's bytes, without parsing it.

    Parameters
    ----------
    path : path-like
        The submission file.
    max_bytes : int
        Size cap (as for :func:`read_submission`).

    Returns
    -------
    (str, str)
        ``(hex digest, "")``, or ``("", why not)`` for a file that is not a regular file,
        is a symbolic link, cannot be read or is over ``max_bytes``; the error is the same
        text :func:`read_submission` gives, and ``digest`` equals its ``Intake.digest``.
        Never raises and never blocks.
    """
    try:
        raw, error = read_capped(path, int(max_bytes))
    except Exception as exc:  # a path of the wrong type, say
        return "", _unreadable(exc)
    if raw is None:
        return "", error
    return hashlib.sha256(raw).hexdigest(), ""


# --------------------------------------------------------------------------- rebuilding

class _Repairs:
    """What was changed while rebuilding a notebook (for the intake's note)."""

    def __init__(self):
        self.items: list[str] = []
        self.count = 0
        self.trimmed = False
        self.budget = MAX_METADATA_ITEMS

    def add(self, where: str, key) -> None:
        self.count += 1
        if len(self.items) < 5:
            self.items.append(f"{where} {clean_text(key, 40)!r}")

    def note(self) -> str:
        parts = []
        if self.items:
            shown = ", ".join(self.items)
            more = f" and {self.count - len(self.items)} more" if self.count > len(self.items) else ""
            parts.append(f"invalid metadata dropped or repaired: {shown}{more}")
        if self.trimmed:
            parts.append(f"metadata nested over {MAX_METADATA_DEPTH} levels or beyond "
                         f"{MAX_METADATA_ITEMS} values dropped")
        return "; ".join(parts)


def _bounded(value: dict, repairs: _Repairs) -> dict:
    """A plain copy of the JSON object ``value``, bounded in depth and size, without recursion.

    Containers deeper than :data:`MAX_METADATA_DEPTH` and values beyond the repairs'
    budget are dropped; strings are made encodable; non-finite floats become ``None``.
    """
    root: dict = {}
    stack = [(value, root, 1)]
    while stack:
        source, target, depth = stack.pop()
        pairs = source.items() if isinstance(source, dict) else enumerate(source)
        for key, item in pairs:
            if repairs.budget <= 0:
                repairs.trimmed = True
                break
            repairs.budget -= 1
            if isinstance(item, (dict, list)):
                if depth >= MAX_METADATA_DEPTH:
                    repairs.trimmed = True
                    continue
                copy: object = {} if isinstance(item, dict) else []
                stack.append((item, copy, depth + 1))
            elif isinstance(item, str):
                copy = encodable(item)
            elif isinstance(item, float) and not math.isfinite(item):
                copy = None
            elif item is None or isinstance(item, (bool, int, float)):
                copy = item
            else:  # not produced by json.loads; converted anyway
                copy = encodable(str(item))
            if isinstance(target, dict):
                target[encodable(str(key))] = copy
            else:
                target.append(copy)
    return root


def _tags(value) -> list | None:
    """``tags`` as the schema wants them (unique strings without commas), or None.

    Linear in the number of tags (a cell may hold tens of thousands).
    """
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list):
        return None
    return list(dict.fromkeys(tag for item in value if isinstance(item, str)
                              for tag in item.split(",") if tag.strip()))


def _cell_metadata(meta: dict, where: str, repairs: _Repairs) -> dict:
    for key in [k for k in meta if k.startswith(_RESERVED_PREFIX)]:
        del meta[key]
        repairs.add(where, key)
    if "tags" in meta:
        fixed = _tags(meta["tags"])
        if fixed != meta["tags"]:
            repairs.add(where, "tags")
        if fixed is None:
            del meta["tags"]
        else:
            meta["tags"] = fixed
    return meta


@functools.lru_cache(maxsize=None)
def _checker(part: str):
    """A compiled validator of a part of the nbformat 4.5 schema.

    ``part`` is ``"metadata"`` (the notebook's metadata) or a definition such as
    ``"code_cell"``. Calling it raises an exception when its argument does not match the
    part. ``fastjsonschema`` is a dependency of nbformat itself.
    """
    import fastjsonschema

    name = nbformat.v4.nbformat_schema[(4, 5)]
    schema = json.loads((Path(nbformat.v4.__file__).parent / name).read_text(encoding="utf-8"))
    if part == "metadata":
        body = schema["properties"]["metadata"]
    else:
        body = {"$ref": f"#/definitions/{part}"}
    return fastjsonschema.compile({"$schema": schema["$schema"],
                                   "definitions": schema["definitions"], **body})


def _valid_metadata(meta: dict, check, where: str, repairs: _Repairs) -> dict:
    """The entries of ``meta`` that ``check`` accepts one by one (and then together)."""
    kept = {}
    for key, value in meta.items():
        try:
            check({key: value})
            kept[key] = value
        except Exception:
            repairs.add(where, key)
    try:
        check(kept)
    except Exception:
        repairs.add(where, "(all)")
        kept = {}
    return kept


def _validated(nb: dict, repairs: _Repairs):
    """``nb`` as a NotebookNode that passes ``nbformat.validate``, dropping what fails.

    Each part is checked with a compiled validator of the schema (the notebook's metadata,
    then each cell, about 20 µs a cell); a part that fails has each metadata entry checked
    alone, and the refused ones are dropped. ``nbformat.validate`` then checks the whole.
    """
    meta_ok = _checker("metadata")
    try:
        meta_ok(nb["metadata"])
    except Exception:
        nb["metadata"] = _valid_metadata(nb["metadata"], meta_ok, "notebook", repairs)
    for index, cell in enumerate(nb["cells"]):
        check = _checker(f"{cell['cell_type']}_cell")
        try:
            check(cell)
        except Exception:
            cell["metadata"] = _valid_metadata(cell["metadata"],
                                               lambda m: check({**cell, "metadata": m}),
                                               f"cell {index + 1}", repairs)
    node = nbformat.from_dict(nb)
    nbformat.validate(node)  # the parts are the schema's: this passes (else an error row)
    return node


def _check_cell_count(cells: list) -> None:
    """Refuse a notebook of more than :data:`MAX_CELLS` cells (before any cell is built)."""
    if len(cells) > MAX_CELLS:
        raise ValueError(f"the notebook has {len(cells)} cells, over the limit of {MAX_CELLS}")


def _rebuild(data: dict, repairs: _Repairs):
    """A clean version-4 notebook from decoded version-4 JSON, or raise ValueError saying why not."""
    cells = data.get("cells")
    if not isinstance(cells, list):
        raise ValueError("not a notebook (no list of cells)")
    _check_cell_count(cells)
    metadata = data.get("metadata")
    metadata = _bounded(metadata, repairs) if isinstance(metadata, dict) else {}
    built, used_ids = [], set()
    for index, cell in enumerate(cells):
        if not isinstance(cell, dict) or not isinstance(cell.get("cell_type"), str):
            raise ValueError(f"cell {index + 1} is not a notebook cell")
        source = cell.get("source", "")
        if isinstance(source, list) and all(isinstance(line, str) for line in source):
            source = "".join(source)
        if not isinstance(source, str):
            raise ValueError(f"cell {index + 1} has no text source")
        kind = cell["cell_type"] if cell["cell_type"] in _CELL_KINDS else "raw"
        meta = cell.get("metadata")
        meta = _bounded(meta, repairs) if isinstance(meta, dict) else {}
        new = {"cell_type": kind, "id": None,
               "metadata": _cell_metadata(meta, f"cell {index + 1}", repairs),
               "source": encodable(source)}
        if kind == "code":
            new["outputs"] = []
            new["execution_count"] = None
        cell_id = cell.get("id")
        if isinstance(cell_id, str) and _CELL_ID.fullmatch(cell_id) and cell_id not in used_ids:
            new["id"] = cell_id
            used_ids.add(cell_id)
        built.append(new)
    number = 0
    for new in built:
        if new["id"] is None:
            while f"cell-{number}" in used_ids:
                number += 1
            new["id"] = f"cell-{number}"
            used_ids.add(new["id"])
    return _validated({"nbformat": 4, "nbformat_minor": 5, "metadata": metadata, "cells": built},
                      repairs)


def _v3_cell(cell: dict, repairs: _Repairs) -> dict:
    """The fields of a v3 cell that the upgrade reads, with bounded metadata and no outputs.

    Only the metadata counts against the budget of :func:`_bounded`, as for a version-4
    notebook (a source of many lines is not metadata). A source (``input``) that is not text
    becomes ``None``, so that the rebuild refuses the cell.
    """
    kept = {}
    for key in ("cell_type", "level", "collapsed", "language"):
        if isinstance(cell.get(key), (str, int)):
            kept[key] = cell[key]
    for key in ("input", "source"):
        if key in cell:
            text = cell[key]
            lines = isinstance(text, list) and all(isinstance(line, str) for line in text)
            kept[key] = text if isinstance(text, str) or lines else None
    meta = cell.get("metadata")
    kept["metadata"] = _bounded(meta, repairs) if isinstance(meta, dict) else {}
    if kept.get("cell_type") == "code":
        kept["outputs"] = []
    return kept


def _upgraded_v3(data: dict, repairs: _Repairs) -> dict:
    """The version-4 form of decoded nbformat-3 JSON (outputs dropped first)."""
    worksheets = data.get("worksheets")
    if not isinstance(worksheets, list):
        raise ValueError("not a notebook (nbformat 3 without worksheets)")
    cells = []
    for sheet in worksheets:
        sheet_cells = sheet.get("cells") if isinstance(sheet, dict) else None
        if isinstance(sheet_cells, list):
            cells.extend(sheet_cells)
    _check_cell_count(cells)
    trimmed = [_v3_cell(cell, repairs) if isinstance(cell, dict) else cell for cell in cells]
    metadata = data.get("metadata")
    minor = data.get("nbformat_minor")
    v3 = {"nbformat": 3, "nbformat_minor": minor if type(minor) is int else 0,
          "metadata": _bounded(metadata, repairs) if isinstance(metadata, dict) else {},
          "worksheets": [{"cells": trimmed, "metadata": {}}]}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return nbformat.convert(nbformat.from_dict(v3), 4)
    except Exception as exc:  # the upgrade code raises assorted exceptions on odd input
        raise ValueError(f"cannot upgrade this nbformat 3 notebook ({type(exc).__name__})") from None


def _notebook(data, repairs: _Repairs):
    if not isinstance(data, dict):
        raise ValueError("not a notebook (the JSON is not an object)")
    major = data.get("nbformat")
    if type(major) is not int:
        raise ValueError("not a notebook (no nbformat version)")
    if major not in (3, 4):
        raise ValueError(f"notebook format {major} is not supported (only 3 and 4)")
    if major == 3:
        data = _upgraded_v3(data, repairs)
        repairs.budget = MAX_METADATA_ITEMS  # the rebuild bounds the (bounded) metadata again
    return _rebuild(data, repairs)


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a JSON value")


def _parsed(raw: bytes, session, digest: str) -> Intake:
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        return Intake(None, f"the file is not UTF-8 text (bad byte at offset {exc.start})", digest=digest)
    try:
        data = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        return Intake(None, f"the file is not valid JSON (line {exc.lineno}, column {exc.colno}: "
                            f"{exc.msg})", digest=digest)
    except RecursionError:
        return Intake(None, "the file is not valid JSON (nested too deeply)", digest=digest)
    except ValueError as exc:  # NaN, Infinity, an integer of thousands of digits
        return Intake(None, f"the file is not valid JSON ({clean_text(exc, 120)})", digest=digest)
    del text
    repairs = _Repairs()
    try:
        nb = _notebook(data, repairs)
    except ValueError as exc:
        return Intake(None, clean_text(exc, 300), digest=digest)
    notes = [repairs.note()]
    course = nb.metadata.get("course")
    theirs = course.get("session") if isinstance(course, dict) else None
    if theirs is None:
        notes.insert(0, f"the notebook has no session metadata; graded as {session.session_id} anyway")
    elif str(theirs) != session.session_id:
        shown = clean_text(theirs, 40)
        return Intake(None, f"this is the notebook of session {shown!r}, not of "
                            f"{session.session_id} ({session.name})", digest=digest)
    return Intake(nb, note="; ".join(filter(None, notes)), digest=digest)


def read_submission(path, session, *, max_bytes: int = MAX_BYTES) -> Intake:
    """Read the submission at ``path`` for ``session`` (a :class:`grader.authoring.Session`).

    Parameters
    ----------
    path : path-like
        The submission file.
    session : grader.authoring.Session
        The session it is graded for (its id is checked against the notebook's metadata).
    max_bytes : int
        Size cap of the file.

    Returns
    -------
    Intake
        ``nb`` set when it can be graded (a notebook that passes ``nbformat.validate``),
        otherwise ``error`` says why. Never raises and never blocks, whatever the file
        (see the module docstring).
    """
    digest = ""
    try:
        raw, error = read_capped(path, int(max_bytes))
        if raw is None:
            return Intake(None, error)
        digest = hashlib.sha256(raw).hexdigest()
        return _parsed(raw, session, digest)
    except RecursionError:
        return Intake(None, "not a notebook (nested too deeply)", digest=digest)
    except MemoryError:
        return Intake(None, "the notebook is too large to read", digest=digest)
    except Exception as exc:  # whatever else: this submission is invalid, the batch goes on
        return Intake(None, f"the file cannot be read as a notebook ({type(exc).__name__})",
                      digest=digest)
