"""Text that came from a submission, made safe to write anywhere the grader writes.

A notebook controls some of the text the grader records: its file name (the student id), the
class names of the exceptions it raises, the messages of its answers. Such text may hold
terminal escape sequences (``cat grades.csv`` would then draw whatever the student wants),
other control characters, bidirectional overrides (which make a terminal or a browser show
the text in another order than it is stored), lone surrogates (which no UTF-8 file can
hold), or be very long. :func:`clean_text` turns any of it into printable, encodable text;
:func:`clean_tree` applies it to every string of a JSON-like value (a result row), keys
included. :func:`encodable` only replaces lone surrogates, for text kept otherwise as it is
(the sources of a notebook).

Guarantees of :func:`clean_text`, for any input whatsoever (it never raises):

- the result encodes as strict UTF-8 (no lone surrogates) and is in NFC form;
- it holds no character of the Unicode categories ``Cc`` (C0 and C1 controls, DEL, so no
  ESC hence no ANSI/OSC sequence), ``Cf`` (format characters: bidirectional embeddings,
  overrides and isolates, zero-width characters, the byte-order mark, tag characters),
  ``Cs`` (surrogates), ``Zl`` and ``Zp`` (line and paragraph separators), nor any
  noncharacter (``U+FDD0..U+FDEF``, ``U+xxFFFE``, ``U+xxFFFF``); tabs and line breaks
  become spaces (with ``keep_lines``, line breaks become ``\n``), every other such
  character becomes ``?``;
- it is at most ``max_length`` characters long.
"""

from __future__ import annotations

import re
import unicodedata

#: Longest text kept by default (characters).
MAX_TEXT = 2_000
#: Nesting levels :func:`clean_tree` copies; anything deeper becomes ``"…"``.
MAX_TREE_DEPTH = 64
_BAD_CATEGORIES = frozenset({"Cc", "Cf", "Cs", "Zl", "Zp"})
# The ASCII part: C0 controls and DEL (the rest of the check needs the Unicode tables).
_ASCII_UNSAFE = re.compile("[\x00-\x1f\x7f]")
_SPACES = re.compile("\r\n|[\t\n\r\x0b\x0c\x85\u2028\u2029]")
_LINE_BREAKS = re.compile("\r\n|[\n\r\x0b\x0c\x85\u2028\u2029]")
_SURROGATE = re.compile("[\ud800-\udfff]")


def _is_unsafe(char: str) -> bool:
    code = ord(char)
    return (unicodedata.category(char) in _BAD_CATEGORIES
            or 0xFDD0 <= code <= 0xFDEF or (code & 0xFFFE) == 0xFFFE)


def _as_str(text) -> str:
    if isinstance(text, str):
        return str.__str__(text)  # an exact str, whatever a subclass overrides
    try:
        return str(text)
    except Exception:  # an object whose __str__ fails
        try:
            return object.__repr__(text)
        except Exception:
            return "?"


def clean_text(text, max_length: int | None = MAX_TEXT, *, keep_lines: bool = False) -> str:
    """``text`` as printable text: controls, escapes and lone surrogates replaced.

    Parameters
    ----------
    text : object
        Converted with ``str`` first (an object whose ``str`` fails gives its plain repr).
    max_length : int or None
        Longest result in characters (an ellipsis marks a cut); ``None`` keeps everything.
    keep_lines : bool
        Keep the line breaks, each (``\r\n``, ``\r``, a line or paragraph separator...) as
        one ``\n``, the only control character then left: for multi-line text such as an
        answer graded by hand (:mod:`grader.manual`).

    Returns
    -------
    str
        Text without control, format or separator characters (tabs and line breaks become
        spaces, the others ``?``), without lone surrogates (each becomes ``?``) and in NFC
        form, so it encodes as UTF-8 and shows as itself in a terminal, a spreadsheet or a
        web page. See the module docstring for the exact guarantees. Never raises.
    """
    text = _as_str(text)
    limit = None if max_length is None else max(0, int(max_length))
    if limit is not None and len(text) > 2 * limit + 8:
        text = text[:2 * limit + 8]  # cheap first cut; NFC may change the length a little
    if keep_lines:
        lines = "\n".join(clean_text(line, None) for line in _LINE_BREAKS.split(text))
        return _cut(lines, limit)
    text = encodable(text, "?")
    text = unicodedata.normalize("NFC", text)
    text = _SPACES.sub(" ", text)
    if text.isascii():
        text = _ASCII_UNSAFE.sub("?", text)
    else:
        text = "".join("?" if _is_unsafe(c) else c for c in text)
    return _cut(text, limit)


def _cut(text: str, limit: int | None) -> str:
    if limit is not None and len(text) > limit:
        text = text[:max(0, limit - 1)] + "…" if limit else ""
    return text


def encodable(text: str, replacement: str = "\ufffd") -> str:
    """``text`` with each lone surrogate replaced by ``replacement``, so it encodes as UTF-8.

    Every other character, a genuine U+FFFD included, is kept; text without surrogates is
    returned as it is.
    """
    try:
        text.encode("utf-8")
        return text
    except UnicodeEncodeError:
        return _SURROGATE.sub(replacement, text)


def clean_tree(value, max_length: int | None = MAX_TEXT, *, _depth: int = 0):
    """A copy of a JSON-like ``value`` with :func:`clean_text` applied to every string.

    Parameters
    ----------
    value : object
        Usually a result row: dicts, lists, strings, numbers.
    max_length : int or None
        Passed to :func:`clean_text` for every string.

    Returns
    -------
    object
        Dict keys are cleaned too (keys that become equal keep the last value); tuples
        become lists. Numbers, booleans and ``None`` pass unchanged; any other object
        becomes its cleaned ``str``; a value nested deeper than :data:`MAX_TREE_DEPTH`
        becomes ``"…"``. Never raises.
    """
    if isinstance(value, str):
        return clean_text(value, max_length)
    if value is None or isinstance(value, (bool, int, float)):
        return value
    if _depth >= MAX_TREE_DEPTH:
        return "…"
    if isinstance(value, dict):
        return {clean_text(k, max_length): clean_tree(v, max_length, _depth=_depth + 1)
                for k, v in list(value.items())}
    if isinstance(value, (list, tuple)):
        return [clean_tree(v, max_length, _depth=_depth + 1) for v in list(value)]
    return clean_text(value, max_length)
