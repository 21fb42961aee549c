"""The answers to manual questions, read from an executed submission for the review sheet.

A manual question (kind ``"manual"``, :mod:`grader.authoring`) is a markdown cell the
student writes in, or a code cell whose outputs (a figure, printed text) are the answer. The
grader does not score it: it copies the answer into the result row (key ``"answers"``) so
that :mod:`grader.review` can show every student's answer on one page, and the instructor's
scores come back through ``python -m grader review import`` into the gradebook.

The cell is found by its grader metadata (``{"id": <question id>}``, written by
``assign``), else by its cell id (also the question id); a student who deleted it gets
``{"missing": True}``. Everything read here comes from the student's notebook after it ran
in the jail: text is capped and cleaned when the row is written
(:func:`grader.text.clean_tree`), and only PNG and JPEG images whose bytes decode and start
with their format's signature are kept, each and all together under a size cap.
"""

from __future__ import annotations

import base64
import binascii

#: Longest source or output text kept per answer (characters).
MAX_TEXT = 20_000
#: Largest image kept (bytes once decoded), and most images kept per answer.
MAX_IMAGE_BYTES = 2 * 2**20
MAX_IMAGES = 4
#: The image types kept, with the first bytes every such file starts with.
SIGNATURES = {"image/png": b"\x89PNG\r\n\x1a\n", "image/jpeg": b"\xff\xd8\xff"}

PENDING = "graded by hand: not scored yet"


def _text(value) -> str:
    """A notebook text field (a string or a list of strings), capped."""
    if isinstance(value, list):
        value = "".join(part for part in value if isinstance(part, str))
    return value[:MAX_TEXT] if isinstance(value, str) else ""


def image_bytes(mime, data, max_bytes: int | None = None) -> bytes | str:
    """The bytes of the image ``data`` (base64 text, or a notebook's list of lines) of type
    ``mime``, if it is a real PNG or JPEG of at most ``max_bytes``; else why not (a short
    phrase; ``max_bytes`` defaults to :data:`MAX_IMAGE_BYTES`). Never cuts: a cut image would
    still decode."""
    max_bytes = MAX_IMAGE_BYTES if max_bytes is None else max_bytes
    if not isinstance(mime, str) or mime not in SIGNATURES:
        return "not a PNG or JPEG image"
    if isinstance(data, list):
        data = "".join(part for part in data if isinstance(part, str))
    if not isinstance(data, str):
        return "no image data"
    if len(data) > 2 * max_bytes:
        return "too large"
    text = "".join(data.split())
    if len(text) > 4 * (max_bytes // 3 + 1):
        return "too large"
    try:
        raw = base64.b64decode(text, validate=True)
    except (binascii.Error, ValueError):
        return "broken image data"
    if len(raw) > max_bytes:
        return "too large"
    if not raw.startswith(SIGNATURES[mime]):
        return f"not a {mime.split('/')[1].upper()} image"
    return raw


def _image(mime: str, data) -> dict | None:
    """``{"mime", "data"}`` if ``data`` is the base64 of a real image of type ``mime``."""
    raw = image_bytes(mime, data)
    return {"mime": mime, "data": base64.b64encode(raw).decode("ascii")} if isinstance(raw, bytes) else None


def _find(nb, question_id: str):
    cells = nb.get("cells", []) if isinstance(nb, dict) else []
    by_id = None
    for cell in cells:
        if not isinstance(cell, dict):
            continue
        meta = cell.get("metadata", {})
        grader = meta.get("grader") if isinstance(meta, dict) else None
        if isinstance(grader, dict) and grader.get("id") == question_id:
            return cell
        if by_id is None and cell.get("id") == question_id:
            by_id = cell
    return by_id


def answer_of(nb, question_id: str) -> dict:
    """The answer to manual question ``question_id`` in the executed notebook ``nb``.

    Returns
    -------
    dict
        ``{"cell_type", "source", "text", "images"}``: the cell's type (``"markdown"`` or
        ``"code"``), its source, the text of its outputs (streams and ``text/plain``
        results, for a code cell) and its images (a list of ``{"mime", "data"}``, base64);
        or ``{"missing": True}`` when the notebook has no such cell. Never raises.
    """
    cell = _find(nb, question_id)
    if cell is None or cell.get("cell_type") not in ("markdown", "code"):
        return {"missing": True}
    texts, images = [], []
    for output in cell.get("outputs", []) if cell.get("cell_type") == "code" else []:
        if not isinstance(output, dict):
            continue
        if output.get("output_type") == "stream":
            texts.append(_text(output.get("text")))
            continue
        data = output.get("data")
        if not isinstance(data, dict):
            continue
        found = [_image(mime, data[mime]) for mime in SIGNATURES if mime in data]
        found = [image for image in found if image is not None][:1]
        if found and len(images) < MAX_IMAGES:
            images.extend(found)
        elif "text/plain" in data:
            texts.append(_text(data["text/plain"]))
    return {"cell_type": cell["cell_type"], "source": _text(cell.get("source")),
            "text": "\n".join(t for t in texts if t)[:MAX_TEXT], "images": images}


def clean_answers(answers) -> dict:
    """``answers`` (``{question id: answer}``, as :func:`answers_of` gives them) made safe to
    write: texts cleaned with their line breaks kept (:func:`grader.text.clean_text`),
    images kept only when they are still real images (never cut: a cut image would show as
    a broken one). Anything malformed becomes ``{"missing": True}``. Never raises."""
    from grader.text import clean_text

    out = {}
    for qid, answer in (answers.items() if isinstance(answers, dict) else ()):
        qid = clean_text(qid, 64)
        if not isinstance(answer, dict) or answer.get("cell_type") not in ("markdown", "code"):
            out[qid] = {"missing": True}
            continue
        images = answer.get("images") if isinstance(answer.get("images"), list) else []
        kept = [_image(i.get("mime"), i.get("data")) for i in images[:MAX_IMAGES]
                if isinstance(i, dict) and i.get("mime") in SIGNATURES]
        out[qid] = {"cell_type": answer["cell_type"],
                    "source": clean_text(answer.get("source", ""), MAX_TEXT, keep_lines=True),
                    "text": clean_text(answer.get("text", ""), MAX_TEXT, keep_lines=True),
                    "images": [image for image in kept if image is not None]}
    return out


def answers_of(nb, session) -> dict:
    """``{question id: answer}`` (:func:`answer_of`) for the manual questions of ``session``."""
    return {q.id: answer_of(nb, q.id) for q in session.manual_questions}
