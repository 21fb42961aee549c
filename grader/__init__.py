"""The grader of the course kit: author a session once, generate the student notebook, grade a class.

One module per step: :mod:`grader.authoring` reads a session source, :mod:`grader.assign`
writes the student notebook, :mod:`grader.lms` collects an LMS download into a folder (reading it with
:mod:`grader.lms_entries`), :mod:`grader.finding` lists a folder's submissions and
:mod:`grader.intake` reads each one, :mod:`grader.run` executes one in a jailed kernel
(:mod:`grader.sandbox`, with :mod:`grader.cgroup` and :mod:`grader.watch` bounding it as a
whole, and :mod:`grader.kernel` launching it), :mod:`grader.answers` reads the answers inside
the kernel and :mod:`grader.extract` and :mod:`grader.compare` check and score them in the
grader, :mod:`grader.batch` grades a folder (locally, or on a Dask cluster with
:mod:`grader.cluster`), :mod:`grader.report` writes the grade sheet and feedback pages,
:mod:`grader.gradebook` keeps a course's grades (its command line in
:mod:`grader.gradebook_cli`) and :mod:`grader.exports` writes the files an
LMS imports, and :mod:`grader.similarity` ranks pairs of submissions by shared code.
:mod:`grader.text` cleans text from submissions and :mod:`grader.files` removes what a
notebook left behind.
"""

import sys


def skip_unused_import_cost() -> None:
    """Keep jsonschema from loading its optional ``rfc3987_syntax`` format plugin.

    nbformat imports jsonschema, which imports that plugin when installed; the plugin
    compiles dozens of grammars at import (about a second, paid by every process that
    grades: the command line, its local workers, each Dask worker), for IRI format checks
    that nbformat never asks for. Marking the module as absent in the calling process makes
    jsonschema skip it; nothing else changes. It has no effect once jsonschema is imported.
    """
    if "jsonschema" not in sys.modules:
        sys.modules.setdefault("rfc3987_syntax", None)
