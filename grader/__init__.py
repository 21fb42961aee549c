"""The grader of the course kit: author a session once, generate the student notebook, grade a class.

One module per step: :mod:`grader.authoring` reads a session
source, :mod:`grader.assign` writes the student notebook, :mod:`grader.intake` reads the
submissions, :mod:`grader.run` executes one in a jailed kernel (:mod:`grader.sandbox`),
:mod:`grader.extract` and :mod:`grader.compare` read and score its answers,
:mod:`grader.batch` grades a folder (locally, or on a Dask cluster with
:mod:`grader.cluster`) and :mod:`grader.report` writes the grade sheet and feedback pages.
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
