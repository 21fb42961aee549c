"""clean_text and clean_tree: whatever a submission makes the grader write comes out printable."""

from __future__ import annotations

import unicodedata

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from grader.text import MAX_TEXT, MAX_TREE_DEPTH, clean_text, clean_tree, encodable

#: Characters that must never survive: ESC and the other C0/C1 controls, DEL, bidi
#: embeddings, overrides and isolates, marks, zero-width characters, BOM, separators.
FORBIDDEN = ([chr(c) for c in range(0x20)] + [chr(c) for c in range(0x7F, 0xA0)]
             + list("\u061c\u200b\u200c\u200d\u200e\u200f\u202a\u202b\u202c\u202d\u202e"
                    "\u2028\u2029\u2060\u2066\u2067\u2068\u2069\ufeff\U000e0041\ufffe\uffff"))


def assert_printable(text: str) -> None:
    text.encode("utf-8")  # strict: no lone surrogate
    assert unicodedata.normalize("NFC", text) == text
    for char in text:
        assert char not in FORBIDDEN, repr(char)
        assert unicodedata.category(char) not in ("Cc", "Cf", "Cs", "Zl", "Zp"), repr(char)


@pytest.mark.parametrize("text", [
    "\x1b[2J\x1b[31mA+\x1b[0m",                    # ANSI: clear screen, colours
    "\x1b]8;;http://evil.example\x1b\\click\x1b]8;;\x1b\\",  # OSC 8 hyperlink
    "\x1b]0;new title\x07",                        # OSC window title, BEL
    "\x9b31m C1 CSI",                              # 8-bit CSI
    "admin\u202egpj.exe",                          # right-to-left override
    "\u2066isolate\u2069 \u200bzero\u200dwidth",
    "line\nbreak\r\nand\ttab\x0bvt\x0cff\x85nel\u2028ls",
    "lone \ud800 and \udcff surrogates",
    "nul\x00 del\x7f",
    "tag\U000e0041chars",
])
def test_hostile_text_comes_out_printable(text):
    cleaned = clean_text(text)
    assert_printable(cleaned)
    assert "\x1b" not in cleaned and len(cleaned) > 0


def test_plain_text_is_kept_and_breaks_become_spaces():
    assert clean_text("José Ñúñez, 3/4 = 0.75 ✓ 学生") == "José Ñúñez, 3/4 = 0.75 ✓ 学生"
    assert clean_text("a\nb\r\nc\td") == "a b c d"
    assert clean_text("e\u0301") == "\u00e9"  # NFC


def test_each_lone_surrogate_becomes_one_replacement_and_nothing_else_changes():
    assert clean_text("a\ud800b\udfff\udc00c \ufffd") == "a?b??c \ufffd"
    assert encodable("a\ud800b \ufffd") == "a\ufffdb \ufffd"
    assert encodable("x\ud800", "?") == "x?"
    plain = "José \x1b ✓"
    assert encodable(plain) is plain


def test_length_is_capped_with_an_ellipsis():
    assert clean_text("x" * 10_000) == "x" * (MAX_TEXT - 1) + "…"
    assert len(clean_text("é" * 50, 10)) == 10
    assert clean_text("abc", 0) == "" and clean_text("abc", None) == "abc"
    assert len(clean_text("\x1b" * 10**6, 100)) == 100


def test_any_object_becomes_text():
    class Loud:
        def __str__(self):
            raise RuntimeError("no")

    class Sly(str):
        def __str__(self):
            return "\x1b[31m"

    assert clean_text(None) == "None" and clean_text(3.5) == "3.5"
    assert "Loud" in clean_text(Loud())
    assert clean_text(Sly("plain")) == "plain"
    assert clean_text(b"\x1b[31m") == "b'\\x1b[31m'"  # the repr of bytes is printable already


@settings(max_examples=300, deadline=None)
@given(st.text(alphabet=st.characters(min_codepoint=0, max_codepoint=0x10FFFF), max_size=60),
       st.one_of(st.none(), st.integers(0, 80)))
def test_every_text_comes_out_printable_and_bounded(text, limit):
    cleaned = clean_text(text, limit)
    assert_printable(cleaned)
    if limit is not None:
        assert len(cleaned) <= limit


def test_clean_tree_cleans_keys_and_values_and_keeps_numbers():
    row = {"student\x1b": "\x1b[31meve", "total": 3.5, "ok": True, "none": None, "n": 2,
           "questions": {"q1": {"message": "\u202eevil", "points": 1.0}}, "list": ("a\n", 1)}
    cleaned = clean_tree(row)
    assert cleaned == {"student?": "?[31meve", "total": 3.5, "ok": True, "none": None, "n": 2,
                       "questions": {"q1": {"message": "?evil", "points": 1.0}}, "list": ["a ", 1]}
    assert clean_tree(object()).startswith("<object object")


def test_clean_tree_survives_deep_values():
    deep: list = []
    node = deep
    for _ in range(10_000):
        node.append([])
        node = node[0]
    cleaned = clean_tree(deep)
    depth = 0
    while isinstance(cleaned, list):
        cleaned = cleaned[0]
        depth += 1
    assert cleaned == "…" and depth == MAX_TREE_DEPTH


def test_keep_lines_keeps_only_the_line_breaks():
    text = "one\r\ntwo\rthree\u2029four\x0bfive\tsix\x1b]0;title\x07\u202eend"
    assert clean_text(text, None, keep_lines=True) == "one\ntwo\nthree\nfour\nfive six?]0;title??end"
    assert clean_text(text, None) == "one two three four five six?]0;title??end"
    assert clean_text("a\n" * 50, 10, keep_lines=True) == "a\na\na\na\na…"


@settings(max_examples=300, deadline=None)
@given(st.text())
def test_keep_lines_leaves_no_other_control_character(text):
    cleaned = clean_text(text, 500, keep_lines=True)
    cleaned.encode("utf-8")
    assert len(cleaned) <= 500
    assert all(c == "\n" or unicodedata.category(c) not in ("Cc", "Cf", "Cs", "Zl", "Zp")
               for c in cleaned)
