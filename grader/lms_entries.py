"""What an LMS download holds, read safely: its entries, their decoded names and times.

The reading half of :mod:`grader.lms` (see its docstring, *Safety* and *Names*): the members of
a zip (the download, or a zip nested in a student's files) or the files of a folder, listed
without extracting anything, each an :class:`_Item` that reads its bytes within a cap and a
budget. Entries that cannot be used are returned as ``(label, why)`` refusals, never raised.
"""

from __future__ import annotations

import dataclasses
import datetime as dt
import io
import os
import re
import stat
import struct
import unicodedata
import zipfile
import zlib
from pathlib import Path

from grader.intake import MAX_FOLDER_DEPTH, megabytes, read_capped, display_name
from grader.text import clean_text

_DRIVE = re.compile(r"^[A-Za-z]:")


class _Refused(Exception):
    """An entry or member that cannot be used; the message says why."""


# --------------------------------------------------------------------------- names

def _nfc(text: str) -> str:
    return clean_text(unicodedata.normalize("NFC", text), None)


def _extra_fields(info: zipfile.ZipInfo):
    """Yield ``(tag, body)`` for each extra field of a zip member (malformed tails ignored)."""
    extra = info.extra or b""
    at = 0
    while at + 4 <= len(extra):
        tag, size = struct.unpack_from("<HH", extra, at)
        yield tag, extra[at + 4:at + 4 + size]
        at += 4 + size


def _unicode_path_extra(info: zipfile.ZipInfo, raw: bytes) -> str | None:
    """The Info-ZIP Unicode path (extra field 0x7075) of ``info``, if valid for ``raw``."""
    for tag, body in _extra_fields(info):
        if tag == 0x7075 and len(body) >= 5 and body[0] == 1:
            if struct.unpack_from("<I", body, 1)[0] == zlib.crc32(raw):
                try:
                    return body[5:].decode("utf-8")
                except UnicodeDecodeError:
                    return None
    return None


def _member_name(info: zipfile.ZipInfo) -> str:
    """The decoded name of a zip member (see the module docstring, *Names*)."""
    name = info.filename
    if not info.flag_bits & 0x800:
        try:
            raw = name.encode("cp437")
        except UnicodeEncodeError:  # decoded with another metadata encoding: keep it
            raw = None
        if raw is not None:
            unicode_path = _unicode_path_extra(info, raw)
            if unicode_path is not None:
                name = unicode_path
            else:
                try:
                    name = raw.decode("utf-8")
                except UnicodeDecodeError:
                    name = raw.decode("cp437")
    return _nfc(name)


def _split(name: str) -> tuple[list[str], str]:
    """The components of an entry name and "" if it is safe, else ``([], why not)``."""
    name = name.replace("\\", "/")
    if name.startswith("/") or _DRIVE.match(name):
        return [], "an absolute path, refused (nothing is extracted outside the folder)"
    parts = [p for p in name.split("/") if p not in ("", ".")]
    if ".." in parts:
        return [], "a path with '..', refused (nothing is extracted outside the folder)"
    return parts, ""


def _hidden(parts) -> bool:
    return any(p.startswith(".") or p == "__MACOSX" for p in parts)


def _is_notebook(name: str) -> bool:
    return name.lower().endswith(".ipynb")


def _is_zip(name: str) -> bool:
    return name.lower().endswith(".zip")


# --------------------------------------------------------------------------- times

def _zip_time(info: zipfile.ZipInfo) -> dt.datetime | None:
    """The entry's time: the extended time stamp (UTC) if present, else the naive DOS time."""
    for tag, body in _extra_fields(info):
        if tag == 0x5455 and len(body) >= 5 and body[0] & 1:
            seconds = struct.unpack_from("<i", body, 1)[0]
            try:
                return dt.datetime.fromtimestamp(seconds, dt.timezone.utc)
            except (OverflowError, OSError, ValueError):
                break
    try:
        return dt.datetime(*info.date_time)
    except (TypeError, ValueError):
        return None


def _iso(moment: dt.datetime | None) -> str:
    return "" if moment is None else moment.isoformat(timespec="seconds")


def _order(moment: dt.datetime | None) -> float:
    """A number ordering times (a naive time is read as UTC, for ordering only)."""
    if moment is None:
        return float("-inf")
    if moment.tzinfo is None:
        moment = moment.replace(tzinfo=dt.timezone.utc)
    return moment.timestamp()


# --------------------------------------------------------------------------- items

@dataclasses.dataclass
class _Budget:
    """What one student may still cost (members of nested zips, bytes read)."""

    members: int
    bytes: int


@dataclasses.dataclass
class _Item:
    """A file of the download: its decoded path, its size, its time and how to read it."""

    parts: list
    label: str
    size: int
    time: dt.datetime | None
    archive: object = None   # a zipfile.ZipFile, or None for a file of a folder source
    info: object = None      # the zipfile.ZipInfo, or the pathlib.Path of the file
    depth: int = 0
    top: str = ""            # the first component of the name as stored (before decoding)

    @property
    def name(self) -> str:
        return self.parts[-1] if self.parts else ""

    def read(self, cap: int, budget: _Budget) -> bytes:
        """The bytes, at most ``cap`` and within ``budget``; ``_Refused`` otherwise."""
        cap = min(cap, budget.bytes)
        if self.size > cap:
            raise _Refused(f"it would inflate to {megabytes(self.size)}, over the "
                           f"{megabytes(cap)} limit")
        if self.archive is None:
            data = _read_regular(self.info, cap)
        else:
            try:
                with self.archive.open(self.info) as handle:
                    data = handle.read(cap + 1)
            except RuntimeError as exc:  # encrypted
                raise _Refused(f"it cannot be read ({clean_text(exc, 120)})") from None
            except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError,
                    NotImplementedError) as exc:
                raise _Refused(f"it cannot be read, the zip is damaged ({type(exc).__name__}: "
                               f"{clean_text(exc, 120)})") from None
        if len(data) > cap:
            raise _Refused(f"it inflates past the {megabytes(cap)} limit")
        budget.bytes -= len(data)
        return data


def _read_regular(path: Path, cap: int) -> bytes:
    """The bytes of the regular file ``path``, at most ``cap``; ``_Refused`` saying why not.

    The intake's safe read (:mod:`grader.intake`): never follows a link, never blocks,
    refuses a file over the cap.
    """
    data, why = read_capped(path, cap)
    if data is None:
        raise _Refused(why)
    return data


def _entry_count(tail: bytes) -> int | None:
    """The entry count of a zip from its last bytes (end records), or None if not found."""
    at = tail.rfind(b"PK\x05\x06")
    if at < 0 or at + 22 > len(tail):
        return None
    count = struct.unpack_from("<H", tail, at + 10)[0]
    if count == 0xFFFF:
        locator = tail.rfind(b"PK\x06\x06", 0, at)
        if locator >= 0 and locator + 40 <= len(tail):
            return struct.unpack_from("<Q", tail, locator + 32)[0]
    return count


def _zip_items(archive: zipfile.ZipFile, prefix: str, depth: int, refused: list,
               skipped: list) -> list[_Item]:
    """The regular-file members of ``archive`` as items; refusals and skips appended."""
    items = []
    for info in archive.infolist():
        name = _member_name(info)
        label = prefix + name
        if info.is_dir():
            continue
        parts, unsafe = _split(name)
        if unsafe:
            refused.append((label, unsafe))
            continue
        if not parts:
            continue
        mode = info.external_attr >> 16
        kind = stat.S_IFMT(mode)
        if kind == stat.S_IFLNK:
            refused.append((label, "a symbolic link, refused"))
            continue
        if kind not in (0, stat.S_IFREG):
            refused.append((label, "not a regular file, refused"))
            continue
        if _hidden(parts):
            skipped.append((label, "hidden or system entry"))
            continue
        if info.flag_bits & 0x1:
            refused.append((label, "an encrypted entry, refused"))
            continue
        top = info.filename.replace("\\", "/").lstrip("/").split("/")[0]
        items.append(_Item(parts, label, info.file_size, _zip_time(info), archive, info, depth,
                           top + ("/" if len(parts) > 1 else "")))
    return items


def _open_zip(data_or_path, limit: int, what: str) -> zipfile.ZipFile:
    """A ZipFile over bytes or a path, after checking its entry count; ``_Refused`` if not."""
    try:
        if isinstance(data_or_path, (bytes, bytearray)):
            tail = bytes(data_or_path[-(65557 + 56):])
            handle = io.BytesIO(data_or_path)
        else:
            with open(data_or_path, "rb") as raw:
                raw.seek(0, os.SEEK_END)
                size = raw.tell()
                raw.seek(max(0, size - 65557 - 56))
                tail = raw.read()
            handle = data_or_path
        count = _entry_count(tail)
        if count is None:
            raise _Refused(f"{what} is not a zip file")
        if count > limit:
            raise _Refused(f"{what} has {count} entries, over the limit of {limit}")
        return zipfile.ZipFile(handle)
    except _Refused:
        raise
    except (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, NotImplementedError,
            struct.error) as exc:
        raise _Refused(f"{what} cannot be read as a zip ({type(exc).__name__})") from None


def _folder_items(folder: Path, max_members: int, exclude: Path, refused: list,
                  skipped: list) -> list[_Item]:
    """The regular files under ``folder`` as items (bounded walk, links not followed)."""
    items: list[_Item] = []
    seen = 0
    stack = [(folder, [], [], "")]
    excluded = _identity(exclude) if exclude is not None else None
    while stack:
        here, parts, labels, top = stack.pop()
        try:
            with os.scandir(here) as listing:
                entries = sorted(listing, key=lambda e: e.name)
        except OSError as exc:
            refused.append(("/".join(labels) + "/", f"the folder cannot be listed "
                            f"({exc.strerror or type(exc).__name__})"))
            continue
        for entry in entries:
            seen += 1
            if seen > max_members:
                refused.append((str(folder), f"over {max_members} entries: the rest "
                                "was not looked at"))
                return items
            shown = display_name(entry.name)
            label = "/".join(labels + [shown])
            try:
                info = entry.stat(follow_symlinks=False)
            except OSError:
                refused.append((label, "the entry cannot be looked at"))
                continue
            if entry.name.startswith(".") or entry.name == "__MACOSX":
                skipped.append((label, "hidden or system entry"))
                continue
            if stat.S_ISLNK(info.st_mode):
                refused.append((label, "a symbolic link, refused"))
            elif stat.S_ISDIR(info.st_mode):
                if excluded is not None and _identity(entry.path) == excluded:
                    continue
                if len(parts) >= MAX_FOLDER_DEPTH + 1:
                    refused.append((label + "/", f"more than {MAX_FOLDER_DEPTH + 1} folders "
                                    "deep: not looked at"))
                else:
                    stack.append((Path(entry.path), parts + [shown], labels + [shown],
                                  top or repr(entry.name)[1:-1] + "/"))
            elif stat.S_ISREG(info.st_mode):
                moment = dt.datetime.fromtimestamp(info.st_mtime, dt.timezone.utc).replace(microsecond=0)
                items.append(_Item(parts + [shown], label, info.st_size, moment, None,
                                   Path(entry.path), 0, top or repr(entry.name)[1:-1]))
            else:
                refused.append((label, "not a regular file, refused"))
    return items


def _identity(path) -> tuple | None:
    try:
        info = os.stat(path)
    except OSError:
        return None
    return info.st_dev, info.st_ino
