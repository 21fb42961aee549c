"""The book's examples of Section 1.3 (Table 1.1) as builders of :class:`course.FiniteMDP`.

Each builder names its parameters in words (the book's symbol is in its docstring) and sets
``mu`` to the example's start.  The bakery (Example 1.1) has no state: see
:mod:`course.examples.bakery`.
"""

from . import bakery
from .bike_store import bike_store
from .machine_replacement import machine_replacement
from .riverswim import riverswim
from .safe_or_risky import safe_or_risky
from .stopping import photo_booth, secretary
from .treatments import bayes_bandit
from .windy_hike import windy_hike

__all__ = ["bakery", "bike_store", "windy_hike", "riverswim", "photo_booth", "secretary",
           "machine_replacement", "bayes_bandit", "safe_or_risky"]
