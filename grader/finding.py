"""Find the submissions of a folder: one entry per student id, never raising, never blocking.

Layout: a submissions folder holds ``<student>.ipynb`` files, or ``<student>/`` folders with
exactly one notebook each (any name, at most :data:`MAX_FOLDER_DEPTH` folders down;
``.ipynb_checkpoints`` and other hidden entries are ignored). The student id is the file
stem or the folder name. Reading one notebook is :mod:`grader.intake`'s part.

What is guaranteed
------------------
:func:`find_submissions` raises only ``ValueError``, and only when the submissions folder
itself is missing, is not a folder or cannot be listed. For any entry whatsoever (a named
pipe, a device, a symbolic link, a name that is not UTF-8, a folder nested thousands of
levels deep or holding a million files) it neither raises nor blocks: it only lists folders
and reads file types (``lstat``), never opens a file, and scans at most
:data:`MAX_FOLDER_ENTRIES` entries and :data:`MAX_FOLDER_DEPTH` levels per student folder.
Student ids are display text (:func:`display_name`): the raw bytes of a name are decoded as
UTF-8, else cp1252, else Latin-1 (``Jos\\xe9`` gives ``José``), put in NFC form and cleaned
with :func:`grader.text.clean_text` (no control or bidirectional characters). The result
holds at most one entry per student id: when several entries give the same id (a file and a
folder, the same name in NFC and NFD, in UTF-8 and Latin-1), that id gets a single entry
with ``path=None`` and a ``problem`` naming every one of them; nothing is merged.

Result files are named by :func:`file_key`, which is injective and always gives a valid file
name of at most :data:`MAX_KEY_BYTES` bytes (see there).
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
import stat
from pathlib import Path

from grader.text import clean_text

#: Longest file key, in bytes (the key gets ``.json`` or ``.html`` appended).
MAX_KEY_BYTES = 100
#: Deepest folder below a student's folder searched for the notebook.
MAX_FOLDER_DEPTH = 8
#: Most entries scanned inside one student's folder.
MAX_FOLDER_ENTRIES = 10_000

# Bytes a file key keeps as themselves; every other byte of the UTF-8 form is "~XX".
_KEY_SAFE = frozenset(b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789._@+-")
_KEY_ESCAPE = "~"
_KEY_LONG = "~~"  # never made by the escape form: there "~" is always followed by hex digits
_KEY_PREFIX = MAX_KEY_BYTES - len(_KEY_LONG) - 64


@dataclasses.dataclass(frozen=True)
class Submission:
    """One entry of a submissions folder.

    Attributes
    ----------
    student : str
        The student id (file stem or folder name, decoded and cleaned for display).
    path : pathlib.Path or None
        The notebook file; ``None`` when the entry has no usable notebook.
    problem : str
        Why the entry cannot be graded ("" when it can be read).
    """

    student: str
    path: Path | None
    problem: str = ""

    @property
    def key(self) -> str:
        """A file-name-safe version of the student id, unique per id (:func:`file_key`)."""
        return file_key(self.student)


# --------------------------------------------------------------------------- names

def file_key(student) -> str:
    """A file name for ``student``'s result and feedback files: injective, safe, bounded.

    Parameters
    ----------
    student : str
        Any text (lone surrogates included); another object is converted with ``str``.

    Returns
    -------
    str
        The *escape form*: the UTF-8 bytes of ``student`` (lone surrogates encoded with
        ``surrogatepass``), where ``A-Z a-z 0-9 . _ @ + -`` stand for themselves and every
        other byte, a leading ``.`` and ``~`` itself included, is written ``~XX`` (two
        upper-case hex digits). ``alice.smith`` stays ``alice.smith``; ``José`` gives
        ``Jos~C3~A9``. Decoding the escape form gives ``student`` back, so two ids never
        share it. When it is empty or longer than :data:`MAX_KEY_BYTES`, the key is instead
        its first characters (at most 34, never cutting an escape) followed by ``~~`` and
        the SHA-256 (hex) of the UTF-8 bytes: ``~~`` never occurs in an escape form, so a
        long key never equals a short one, and two long keys are equal only for equal
        SHA-256 digests. The key is at most 100 ASCII bytes, never starts with ``.``, and
        holds no ``/``, no NUL and no space.
    """
    text = student if isinstance(student, str) else str(student)
    raw = str.__str__(text).encode("utf-8", "surrogatepass")
    # each byte gives at least one character: only the start of a long id needs escaping
    escaped = "".join(chr(b) if b in _KEY_SAFE and not (i == 0 and b == 0x2E) else f"~{b:02X}"
                      for i, b in enumerate(raw[:MAX_KEY_BYTES + 1]))
    if escaped and len(escaped) <= MAX_KEY_BYTES:
        return escaped
    prefix = escaped[:_KEY_PREFIX]
    cut = prefix.rfind(_KEY_ESCAPE, max(0, len(prefix) - 2))
    if cut >= 0:  # do not keep half of an escape
        prefix = prefix[:cut]
    return prefix + _KEY_LONG + hashlib.sha256(raw).hexdigest()


def display_name(name) -> str:
    """A file or folder name as the text to show and to use as a student id.

    Parameters
    ----------
    name : str or bytes
        A name as ``os.listdir`` gives it (undecodable bytes as surrogate escapes).

    Returns
    -------
    str
        The raw bytes decoded as UTF-8, else as cp1252, else as Latin-1, in NFC form and
        cleaned with :func:`grader.text.clean_text` (no length cut). Never raises.
    """
    try:
        raw = bytes(name) if isinstance(name, (bytes, bytearray)) else os.fsencode(name)
    except (UnicodeError, TypeError, ValueError):
        return clean_text(name, None)
    for codec in ("utf-8", "cp1252"):
        try:
            return clean_text(raw.decode(codec), None)
        except UnicodeDecodeError:
            continue
    return clean_text(raw.decode("latin-1"), None)  # Latin-1 decodes every byte


# --------------------------------------------------------------------------- finding

@dataclasses.dataclass
class _Claim:
    """An entry of the submissions folder, claiming a student id."""

    student: str
    label: str
    notebooks: list
    problem: str = ""


def _notebooks_in(folder: Path) -> tuple[list[Path], bool]:
    """The notebooks under ``folder`` and whether the search stopped at a limit.

    Hidden entries are skipped, symbolic links to folders are not followed, at most
    :data:`MAX_FOLDER_DEPTH` levels and :data:`MAX_FOLDER_ENTRIES` entries are looked at.
    Nothing is opened except folders (``scandir``); an unreadable folder below ``folder``
    is skipped (and counts as a limit); ``OSError`` if ``folder`` itself cannot be listed.
    """
    found: list[Path] = []
    cut = False
    seen = 0
    stack = [(str(folder), 0)]
    while stack and seen <= MAX_FOLDER_ENTRIES:
        here, depth = stack.pop()
        entries = []
        try:
            with os.scandir(here) as listing:
                for entry in listing:
                    seen += 1
                    if seen > MAX_FOLDER_ENTRIES:
                        cut = True
                        break
                    entries.append(entry)
        except OSError:
            if here == str(folder):
                raise  # the student's folder itself: told by find_submissions
            cut = True
            continue
        for entry in sorted(entries, key=lambda e: e.name, reverse=True):
            if entry.name.startswith("."):
                continue
            try:
                is_dir = entry.is_dir(follow_symlinks=False)
            except OSError:
                continue
            if is_dir:
                if depth < MAX_FOLDER_DEPTH:
                    stack.append((entry.path, depth + 1))
                else:
                    cut = True
            elif entry.name.endswith(".ipynb"):
                found.append(Path(entry.path))
    return sorted(found), cut


def _relative_label(folder: Path, path: Path) -> str:
    try:
        parts = path.relative_to(folder).parts
    except ValueError:
        parts = (path.name,)
    return "/".join(display_name(part) for part in parts)


def _claim(folder: Path, name: str) -> _Claim | None:
    """What the entry ``name`` of ``folder`` claims; ``None`` for an entry to ignore."""
    path = folder / name
    mode = os.lstat(path).st_mode
    if stat.S_ISDIR(mode):
        student = display_name(name)
        notebooks, cut = _notebooks_in(path)
        problem = ""
        if not notebooks:
            problem = "the folder holds no .ipynb notebook"
            if cut:
                problem += (f" (searched at most {MAX_FOLDER_DEPTH} folders deep and "
                            f"{MAX_FOLDER_ENTRIES} entries, skipping unreadable folders)")
        return _Claim(student, student + "/", notebooks, problem)
    if name.endswith(".ipynb"):
        # any kind of file: read_submission refuses links, pipes and devices without opening them
        return _Claim(display_name(name[:-len(".ipynb")]), display_name(name), [path])
    if stat.S_ISLNK(mode):
        try:
            to_folder = stat.S_ISDIR(os.stat(path).st_mode)
        except (OSError, ValueError):
            to_folder = False
        if to_folder:
            student = display_name(name)
            return _Claim(student, student + "/", [], "the folder is a symbolic link")
    return None


def _settled(folder: Path, student: str, claims: list[_Claim]) -> Submission:
    """The one entry of ``student``, from every entry of the folder claiming that id."""
    if len(claims) == 1:
        claim = claims[0]
        if claim.problem:
            return Submission(student, None, claim.problem)
        if len(claim.notebooks) == 1:
            return Submission(student, claim.notebooks[0])
        names = ", ".join(_relative_label(folder, p) for p in claim.notebooks[:5])
        more = f" and {len(claim.notebooks) - 5} more" if len(claim.notebooks) > 5 else ""
        return Submission(student, None, f"several notebooks for one student ({names}{more}); "
                                         "keep exactly one")
    labels = [c.label for c in claims]
    names = ", ".join(labels[:5]) + (f" and {len(labels) - 5} more" if len(labels) > 5 else "")
    problem = f"several entries for one student ({names}); keep exactly one"
    if len(set(labels)) < len(labels):  # names that look the same once decoded
        problem += (" (names that differ only in Unicode form, text encoding or control "
                    "characters count as one student)")
    return Submission(student, None, problem)


def find_submissions(folder) -> list[Submission]:
    """List the submissions of ``folder``, sorted by student id, one entry per id.

    Parameters
    ----------
    folder : path-like
        The submissions folder.

    Returns
    -------
    list of Submission
        See the module docstring: never blocks, one entry per student id, ambiguous ids
        and unusable entries marked with a ``problem``.

    Raises
    ------
    ValueError
        If ``folder`` does not exist, is not a folder or cannot be listed.
    """
    folder = Path(folder)
    try:
        if not stat.S_ISDIR(os.stat(folder).st_mode):
            raise ValueError(f"submissions folder {folder} does not exist (not a folder)")
        with os.scandir(folder) as listing:
            names = sorted(entry.name for entry in listing)
    except FileNotFoundError:
        raise ValueError(f"submissions folder {folder} does not exist") from None
    except OSError as exc:
        raise ValueError(f"submissions folder {folder} cannot be listed "
                         f"({exc.strerror or type(exc).__name__})") from None
    claims: dict[str, list[_Claim]] = {}
    for name in names:
        if name.startswith("."):
            continue
        try:
            claim = _claim(folder, name)
        except Exception as exc:  # an entry that vanished or cannot be looked at
            why = exc.strerror if isinstance(exc, OSError) and exc.strerror else type(exc).__name__
            student = display_name(name.removesuffix(".ipynb"))
            claim = _Claim(student, display_name(name), [], f"the entry cannot be read ({why})")
        if claim is not None:
            claims.setdefault(claim.student, []).append(claim)
    return sorted((_settled(folder, student, items) for student, items in claims.items()),
                  key=lambda s: s.student)
