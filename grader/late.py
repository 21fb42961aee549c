"""Late work: a session's due date and late policy, and the penalty of each submission.

A session states its policy in its metadata (``course.late``, :mod:`grader.authoring`) and
the command line may override each field (``grade --due ... --late-policy ...``)::

    "late": {"due": "2026-10-05T23:59:00+02:00", "policy": "penalty",
             "per_day": 10, "cap": 50, "deadline": "2026-10-09T23:59:00+02:00",
             "timezone": "Europe/Paris"}

``policy`` is one of

- ``"none"``: late work is graded like any other (the lateness is still reported);
- ``"penalty"``: each day late, started, costs ``per_day`` percent of the session's points,
  at most ``cap`` percent (default 100); with a ``deadline``, work handed in after it is
  refused as well;
- ``"refuse"``: work handed in after the ``deadline`` (default: the due date) gets no point.

The penalty is a number of points, kept apart from the questions' points: the grade sheet
shows it in a column of its own, the total is ``max(0, sum of points - penalty)``, and the
feedback page says when the work came in, the due date and what it cost. It depends only on
the time, the policy and the session's maximum, never on the scores, so a manual score given
later (:mod:`grader.review`) is not changed by it.

Times
-----
The submission time comes from the LMS download's manifest (:mod:`grader.lms`; the zip
entry's time stamp) or, for a plain folder, from the file's modification time, which an
unzip or a copy may have changed: such rows carry a warning. A time written without a UTC
offset (an MS-DOS zip time, a due date typed without one) is read in ``timezone`` (an IANA
name; default the grading machine's local time zone). A time that cannot be read is a
``ValueError`` for the policy, and a warning (no penalty) for a submission.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import math
import zoneinfo
from pathlib import Path

POLICIES = ("none", "penalty", "refuse")
KEYS = ("due", "policy", "per_day", "cap", "deadline", "timezone")


@dataclasses.dataclass(frozen=True)
class LatePolicy:
    """When a session is due and what lateness costs (see the module docstring).

    Attributes
    ----------
    due : datetime.datetime
        The due date (time-zone aware).
    policy : str
        ``"none"``, ``"penalty"`` or ``"refuse"``.
    per_day : float
        Percent of the session's points lost per day late, started (``"penalty"``).
    cap : float
        Most percent lost to lateness (``"penalty"``).
    deadline : datetime.datetime or None
        After it, work is refused (``"refuse"``: the due date when not given).
    """

    due: _dt.datetime
    policy: str = "none"
    per_day: float = 0.0
    cap: float = 100.0
    deadline: _dt.datetime | None = None

    def to_dict(self) -> dict:
        """Plain JSON data (times in ISO 8601)."""
        return {"due": self.due.isoformat(), "policy": self.policy, "per_day": self.per_day,
                "cap": self.cap,
                "deadline": None if self.deadline is None else self.deadline.isoformat()}


def _zone(name):
    if name is None:
        return None
    if not isinstance(name, str):
        raise ValueError(f"late policy: timezone must be an IANA name such as 'Europe/Paris', "
                         f"got {name!r}")
    try:
        return zoneinfo.ZoneInfo(name)
    except (zoneinfo.ZoneInfoNotFoundError, ValueError):
        raise ValueError(f"late policy: unknown timezone {name!r}") from None


def parse_time(value, zone=None) -> _dt.datetime:
    """An aware datetime from ISO 8601 text (or a datetime); no offset: read in ``zone``
    (default the machine's local time zone). ``ValueError`` if it is not a time."""
    if isinstance(value, _dt.datetime):
        when = value
    elif isinstance(value, str):
        try:
            when = _dt.datetime.fromisoformat(value.strip().replace("Z", "+00:00"))
        except ValueError:
            raise ValueError(f"{value[:60]!r} is not an ISO 8601 time such as "
                             "2026-10-05T23:59:00+02:00") from None
    else:
        raise ValueError(f"{value!r} is not an ISO 8601 time")
    if when.tzinfo is None:
        when = when.replace(tzinfo=zone) if zone is not None else when.astimezone()
    return when


def _percent(value, what: str, default: float) -> float:
    if value is None:
        return default
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
            or not 0 <= value <= 100:
        raise ValueError(f"late policy: {what} must be a percentage between 0 and 100, "
                         f"got {value!r}")
    return float(value)


def make_policy(fields: dict | None) -> LatePolicy | None:
    """The policy of ``fields`` (the metadata ``course.late``, overridden by the command line),
    or None when there is no due date. ``ValueError`` naming any bad field."""
    fields = {k: v for k, v in (fields or {}).items() if v is not None}
    unknown = sorted(set(fields) - set(KEYS))
    if unknown:
        raise ValueError(f"late policy: unknown keys {unknown} (allowed: {list(KEYS)})")
    if "due" not in fields:
        if set(fields) - {"timezone"}:
            raise ValueError("late policy: a policy needs a due date ('due')")
        _zone(fields.get("timezone"))
        return None
    zone = _zone(fields.get("timezone"))
    try:
        due = parse_time(fields["due"], zone)
        deadline = None if "deadline" not in fields else parse_time(fields["deadline"], zone)
    except ValueError as exc:
        raise ValueError(f"late policy: {exc}") from None
    policy = fields.get("policy", "none")
    if policy not in POLICIES:
        raise ValueError(f"late policy: policy must be one of {', '.join(POLICIES)}, got {policy!r}")
    per_day = _percent(fields.get("per_day"), "per_day", 0.0)
    cap = _percent(fields.get("cap"), "cap", 100.0)
    if policy == "penalty" and per_day <= 0:
        raise ValueError("late policy: the 'penalty' policy needs per_day > 0 (percent per day)")
    if policy != "penalty" and ("per_day" in fields or "cap" in fields):
        raise ValueError(f"late policy: per_day and cap apply to the 'penalty' policy, not "
                         f"{policy!r}")
    if policy == "refuse" and deadline is None:
        deadline = due
    if policy == "none" and deadline is not None:
        raise ValueError("late policy: a deadline refuses work: use the policy 'refuse' or "
                         "'penalty'")
    if deadline is not None and deadline < due:
        raise ValueError("late policy: the deadline is before the due date")
    return LatePolicy(due, policy, per_day, cap, deadline)


@dataclasses.dataclass(frozen=True)
class Lateness:
    """What lateness costs one submission.

    Attributes
    ----------
    submitted : str
        When it was handed in (ISO 8601), "" when unknown.
    days : int
        Days late, started (0 when on time or unknown).
    penalty : float
        Points lost (all of the session's when refused).
    refused : bool
        Handed in after the hard deadline.
    message : str
        The sentence for the feedback ("" when on time).
    source : str
        Where the time comes from: ``"lms"``, or ``"file"`` (a file's time, not to be trusted).
    """

    submitted: str
    days: int
    penalty: float
    refused: bool
    message: str
    source: str = "lms"


def assess(policy: LatePolicy, submitted, max_points: float, source: str = "lms") -> Lateness:
    """The lateness of work handed in at ``submitted`` (ISO text, datetime or None).

    ``source`` is where the time comes from: ``"lms"``, or ``"file"`` (a file's time, which
    the message warns may be wrong); it is kept in the result.
    """
    return dataclasses.replace(_assess(policy, submitted, max_points, source), source=source)


def _assess(policy: LatePolicy, submitted, max_points: float, source: str) -> Lateness:
    try:
        when = None if submitted in (None, "") else parse_time(submitted, policy.due.tzinfo)
    except ValueError:
        when = None
    if when is None:
        return Lateness("", 0, 0.0, False, "the submission time is unknown: no late penalty")
    warning = (" (the time is the file's, which a copy or an unzip may have changed)"
               if source == "file" else "")
    late_by = (when - policy.due).total_seconds()
    if late_by <= 0:
        return Lateness(when.isoformat(), 0, 0.0, False, "")
    days = math.ceil(late_by / 86400)
    said = (f"handed in {when.isoformat(timespec='minutes')}, {days} day{'s' * (days > 1)} "
            f"after the due date {policy.due.isoformat(timespec='minutes')}{warning}")
    if policy.deadline is not None and when > policy.deadline:
        return Lateness(when.isoformat(), days, float(max_points), True,
                        f"{said}: after the deadline {policy.deadline.isoformat(timespec='minutes')}, "
                        "so refused (no point)")
    if policy.policy != "penalty":
        return Lateness(when.isoformat(), days, 0.0, False, f"{said}: no penalty")
    percent = min(policy.cap, policy.per_day * days)
    penalty = round(max_points * percent / 100, 6)
    return Lateness(when.isoformat(), days, penalty, False,
                    f"{said}: -{percent:g}% of the session's points ({penalty:g} points)")


def submission_times(folder) -> dict[str, tuple[str, str]]:
    """``{student: (time, source)}`` from the LMS manifest of ``folder``; {} without one."""
    from grader import lms

    sources = lms.manifest_field(folder, "time_source")
    return {student: (when, sources.get(student, "lms"))
            for student, when in lms.manifest_field(folder, "submitted").items()}


def file_time(path) -> str:
    """The modification time of ``path`` (ISO 8601, UTC), "" if it cannot be read."""
    try:
        stamp = Path(path).stat().st_mtime
    except (OSError, TypeError):
        return ""
    return _dt.datetime.fromtimestamp(stamp, _dt.timezone.utc).isoformat()


def apply(row: dict, lateness: Lateness) -> dict:
    """``row`` with its lateness: keys ``penalty`` (the points the policy takes, whatever the
    scores: all of the session's when refused) and ``late``, and the total after the penalty,
    ``max(0, sum of points - penalty)``."""
    row = dict(row)
    points = round(sum(q["points"] for q in row["questions"].values()), 6)
    row["penalty"] = lateness.penalty
    row["late"] = {"submitted": lateness.submitted, "days": lateness.days,
                   "refused": lateness.refused, "message": lateness.message,
                   "source": lateness.source}
    row["total"] = round(max(0.0, points - lateness.penalty), 6)
    return row
