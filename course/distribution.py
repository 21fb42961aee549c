"""Finitely supported laws on the real line and their risk functionals.

The return :math:`W_H` of a finite-horizon MDP takes finitely many values
(Definition 1.16, Remark 1.18), so its law :math:`\\nu^\\pi(s)` (Definition 1.17) is
a finite mixture of Dirac masses.  :class:`Distribution` stores such a law exactly,
as increasing atoms with positive probabilities, and computes the functionals used
in the book on it.  Everything is written for *gains*: the lower tail is the bad one
(Remark 1.11 (iv)), so a quantile at a small level or a CVaR describes bad outcomes.

Numerical conventions (module constants):

- ``MERGE_RTOL``: two atoms closer than ``MERGE_RTOL * max(1, max |atom|)`` are one atom.
- ``PROB_SUM_TOL``: given probabilities must sum to 1 within this tolerance.
- ``QUANTILE_TOL``: slack on cumulative sums when a level is compared to them.
"""

from __future__ import annotations

import math
import numbers
from typing import Callable, Mapping, Sequence

import numpy as np

from .checks import as_generator

__all__ = ["Distribution", "MERGE_RTOL", "PROB_SUM_TOL", "QUANTILE_TOL", "merge_close_values"]

#: Relative merge tolerance: atoms closer than ``MERGE_RTOL * max(1, max |atom|)`` are merged.
MERGE_RTOL = 1e-9

#: Probabilities given to the constructor must sum to 1 within this tolerance (then renormalized).
PROB_SUM_TOL = 1e-9

#: A level ``tau`` that exceeds a cumulative sum by less than this is treated as reached.
#: Cumulative sums of float64 probabilities carry round-off of order ``n * 1e-16``; without
#: the slack, ``quantile(0.3)`` of a law with cumulative sum ``0.29999999999999993`` at an
#: atom would jump to the next atom.
QUANTILE_TOL = 1e-12

# Renormalizing only when the sum is off by more than this keeps the constructor idempotent,
# so that ``Distribution.from_dict(law.to_dict())`` reproduces ``law`` bit for bit.
_RENORMALIZE_TOL = 1e-14


# ------------------------------------------------------------------ input helpers

def merge_close_values(values: np.ndarray, tol: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Group values that agree up to rounding; used wherever returns or partial sums are tabulated.

    Sorted values closer than ``tol`` to their predecessor join its group (gaps chain), and the
    smallest value of each group represents it.

    Parameters
    ----------
    values : ndarray, shape (n,)
        Nonempty.
    tol : float, optional
        Absolute tolerance; by default ``MERGE_RTOL * max(1, max|values|)``.

    Returns
    -------
    representatives : ndarray, shape (k,)
        Increasing.
    index : ndarray of int, shape (n,)
        ``representatives[index[i]]`` stands for ``values[i]``.
    """
    order = np.argsort(values, kind="stable")
    ordered = values[order]
    if tol is None:
        tol = MERGE_RTOL * max(1.0, abs(float(ordered[0])), abs(float(ordered[-1])))
    new_group = np.empty(values.size, dtype=bool)
    new_group[0] = True
    np.greater(np.diff(ordered), tol, out=new_group[1:])
    index = np.empty(values.size, dtype=np.int64)
    index[order] = np.cumsum(new_group) - 1
    return ordered[new_group], index


def _as_vector(x, what: str) -> np.ndarray:
    """A fresh finite float64 vector, or a ValueError naming ``what``."""
    try:
        arr = np.array(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be a numeric array: {exc}") from None
    if arr.ndim != 1:
        raise ValueError(f"{what} must be one-dimensional, got shape {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"{what} has a non-finite entry {float(arr[i])!r} at index {i}")
    return arr


def _real(x, what: str, allow_inf: bool = False) -> float:
    """A real scalar as float (NaN always rejected, infinities only if allowed)."""
    if isinstance(x, (bool, np.bool_)) or not isinstance(x, numbers.Real):
        if isinstance(x, np.ndarray) and x.ndim == 0 and np.issubdtype(x.dtype, np.number):
            x = x.item()
        else:
            raise ValueError(f"{what} must be a real number, got {x!r}")
    x = float(x)
    if math.isnan(x) or (math.isinf(x) and not allow_inf):
        raise ValueError(f"{what} must be a finite real number, got {x!r}")
    return x


def _probability(p, what: str) -> float:
    p = _real(p, what)
    if not 0.0 <= p <= 1.0:
        raise ValueError(f"{what} must lie in [0, 1], got {p!r}")
    return p


def _nonneg_int(k, what: str) -> int:
    if isinstance(k, (bool, np.bool_)):
        raise ValueError(f"{what} must be a nonnegative integer, got {k!r}")
    if isinstance(k, numbers.Integral):
        k = int(k)
    elif isinstance(k, numbers.Real) and float(k).is_integer():
        k = int(k)
    else:
        raise ValueError(f"{what} must be a nonnegative integer, got {k!r}")
    if k < 0:
        raise ValueError(f"{what} must be a nonnegative integer, got {k}")
    return k


def _levels(x, what: str) -> np.ndarray:
    """Levels in (0, 1] as a float array (any shape), or a ValueError naming ``what``."""
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be a number or an array of numbers: {exc}") from None
    bad = ~((arr > 0.0) & (arr <= 1.0))  # also catches NaN
    if bad.any():
        value = float(arr.flat[int(np.argmax(bad.ravel()))])
        raise ValueError(f"{what} must lie in (0, 1], got {value!r}")
    return arr


def _points(x, what: str) -> np.ndarray:
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be a number or an array of numbers: {exc}") from None
    if np.isnan(arr).any():
        raise ValueError(f"{what} contains NaN")
    return arr

def _dot(a: np.ndarray, b: np.ndarray) -> float:
    """Inner product of two vectors of shape (n,).

    ``einsum`` runs in the calling thread; a multithreaded BLAS ``dot`` can be many times
    slower for vectors of 1e4 to 1e6 entries when the cores are busy.
    """
    return float(np.einsum("i,i->", a, b))


def _scalar_or_array(values: np.ndarray, like: np.ndarray):
    return float(values) if like.ndim == 0 else values


def _read_only(arr: np.ndarray) -> np.ndarray:
    arr = np.ascontiguousarray(arr, dtype=np.float64)
    arr.flags.writeable = False
    return arr


# ------------------------------------------------------------------ canonical form

def _canonical(atoms: np.ndarray, probs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sort, drop zero masses, merge close atoms and normalize.

    The inputs must be valid (finite, nonnegative, summing to about 1) and fresh arrays:
    they may be modified in place.

    Atoms are grouped by chaining: a new group starts where the gap to the previous
    atom exceeds ``MERGE_RTOL * max(1, max |atom|)``.  A group becomes one atom at its
    probability-weighted mean (so the mean of the law is kept), computed as an offset
    from the group's first atom so that exact duplicates stay exactly where they were.
    """
    if not probs.all():
        keep = probs > 0.0
        atoms, probs = atoms[keep], probs[keep]
    atoms += 0.0  # turns -0.0 into 0.0
    n = atoms.size
    if n > 1 and not np.all(atoms[1:] >= atoms[:-1]):
        order = np.argsort(atoms)
        probs = probs[order]
        del order
        atoms.sort()  # in place; equal to atoms[order]
    if n > 1:
        tol = MERGE_RTOL * max(1.0, -float(atoms[0]), float(atoms[-1]))
        dup = np.flatnonzero(np.subtract(atoms[1:], atoms[:-1]) <= tol)
        if dup.size:
            dup += 1  # atom dup[k] joins the group of the atom before it
            if 4 * dup.size < n:
                # few merges: keep the first atom of each group and add the others to it;
                # the group of atom dup[k] has output index dup[k] - (k + 1)
                group = dup - np.arange(1, dup.size + 1)
                first, mass = np.delete(atoms, dup), np.delete(probs, dup)
                seg = np.flatnonzero(np.concatenate(([True], group[1:] != group[:-1])))
                hit = group[seg]
                extra = probs[dup]
                mass[hit] += np.add.reduceat(extra, seg)
                offset = np.add.reduceat(extra * (atoms[dup] - first[group]), seg)
                first[hit] += offset / mass[hit]
            else:
                # many merges, hence groups of several atoms on average: segment sums
                new_group = np.ones(n, dtype=bool)
                new_group[dup] = False
                starts = np.flatnonzero(new_group)
                first = atoms[starts]
                mass = np.add.reduceat(probs, starts)
                offset = atoms - np.repeat(first, np.diff(np.append(starts, n)))
                offset *= probs
                first += np.add.reduceat(offset, starts) / mass
            atoms, probs = first, mass
    total = float(probs.sum())
    if abs(total - 1.0) > _RENORMALIZE_TOL:
        probs = probs / total
    return atoms, probs


def _sorted_outer_sum(a: np.ndarray, pa: np.ndarray, b: np.ndarray, pb: np.ndarray):
    """All sums ``a[i] + b[j]`` in increasing order with their probabilities ``pa[i] * pb[j]``.

    Shapes (n,), (n,), (m,), (m,) -> (n*m,), (n*m,).  One ``argsort`` orders the
    probabilities; the sums themselves are sorted in place, which gives the same array.
    """
    atoms = np.add.outer(a, b).reshape(-1)
    probs = np.multiply.outer(pa, pb).reshape(-1)
    order = np.argsort(atoms)
    probs = probs[order]
    del order
    atoms.sort()
    return atoms, probs


def _integer_convolution(a: np.ndarray, pa: np.ndarray, b: np.ndarray, pb: np.ndarray):
    """Law of the sum when all atoms are integers, by accumulating on the integer range.

    Integer-valued returns are common (integer rewards); then no sort is needed: the
    probability of each sum is accumulated with ``bincount``, in O(nm + range).  Returns
    None when the atoms are not all integers, when the range of the sum is much wider
    than the number of pairs, or when the sums are so large (>= 1e8) that integers one
    apart would fall within the merge tolerance.
    """
    lo, hi = float(a[0] + b[0]), float(a[-1] + b[-1])
    width = hi - lo
    if (max(abs(lo), abs(hi)) >= 1e8 or width > 4.0 * a.size * b.size
            or not (np.array_equal(a, np.round(a)) and np.array_equal(b, np.round(b)))):
        return None
    ia = (a - a[0]).astype(np.int64)
    ib = (b - b[0]).astype(np.int64)
    keys = np.add.outer(ia, ib).reshape(-1)
    probs = np.bincount(keys, weights=np.multiply.outer(pa, pb).reshape(-1), minlength=int(width) + 1)
    return lo + np.arange(probs.size, dtype=np.float64), probs


def _unimodal_pmf(log_ratio: np.ndarray, mode: int) -> np.ndarray:
    """Normalized weights w[k] with log(w[k] / w[k-1]) = log_ratio[k] (log_ratio[0] unused).

    The logarithms are accumulated outwards from ``mode`` so that the partial sums stay
    small where the mass is; normalizing by the total makes the result exact to round-off
    without any factorial.
    """
    logw = np.zeros(log_ratio.size)
    logw[mode + 1:] = np.cumsum(log_ratio[mode + 1:])
    if mode > 0:
        logw[:mode] = -np.cumsum(log_ratio[mode:0:-1])[::-1]
    w = np.exp(logw - logw.max())
    return w / w.sum()


# ------------------------------------------------------------------ the class

class Distribution:
    """A probability law on the reals with finite support (Definitions 1.16-1.17).

    Immutable.  The law is :math:`\\sum_i p_i \\delta_{x_i}` with atoms
    :math:`x_0 < x_1 < \\dots` and probabilities :math:`p_i > 0` summing to 1.

    Parameters
    ----------
    atoms : array_like, shape (n,)
        Finite support points, in any order, repetitions allowed.
    probs : array_like, shape (n,)
        Their probabilities: finite, nonnegative, summing to 1 within ``PROB_SUM_TOL``.

    Notes
    -----
    The constructor sorts the atoms, drops zero-probability atoms, merges atoms closer
    than ``MERGE_RTOL * max(1, max |atom|)`` (by chaining consecutive gaps; the merged
    atom sits at the probability-weighted mean of its group, so the mean is kept) and
    renormalizes the probabilities.  The same canonical form is applied to the result
    of every operation (shift, convolution, mixture, map, projection).

    Attributes
    ----------
    atoms : ndarray, shape (n,)
        Strictly increasing float64 support, read-only.
    probs : ndarray, shape (n,)
        Positive float64 probabilities summing to 1, read-only.

    Raises
    ------
    ValueError
        If atoms and probs differ in shape, are empty, not one-dimensional or not finite,
        if a probability is negative, or if their sum is not 1 (the sum is reported).

    Examples
    --------
    The two laws of Example 1.19:

    >>> a = Distribution.point(1.0)
    >>> b = Distribution([0.0, 2.0], [0.5, 0.5])
    >>> a.mean(), b.mean(), a.var(), b.var()
    (1.0, 1.0, 0.0, 1.0)
    >>> b.quantile(0.5)    # the lower median
    0.0
    """

    __slots__ = ("_atoms", "_probs", "_sums")
    __array_ufunc__ = None  # numpy scalars defer to our arithmetic operators

    def __init__(self, atoms, probs):
        atoms = _as_vector(atoms, "atoms")
        probs = _as_vector(probs, "probs")
        if atoms.shape != probs.shape:
            raise ValueError(f"atoms and probs must have the same length, got shapes "
                             f"{atoms.shape} and {probs.shape}")
        if atoms.size == 0:
            raise ValueError("a Distribution needs at least one atom, but atoms is empty")
        if (probs < 0).any():
            i = int(np.argmax(probs < 0))
            raise ValueError(f"probs has a negative entry {float(probs[i])!r} at index {i}")
        total = float(probs.sum())
        if abs(total - 1.0) > PROB_SUM_TOL:
            raise ValueError(f"probs must sum to 1 (within {PROB_SUM_TOL:g}), but their sum is {total!r}")
        self._set(*_canonical(atoms, probs))

    # ------------------------------------------------------------ internals
    def _set(self, atoms: np.ndarray, probs: np.ndarray) -> None:
        object.__setattr__(self, "_atoms", _read_only(atoms))
        object.__setattr__(self, "_probs", _read_only(probs))
        object.__setattr__(self, "_sums", None)  # cumulative sums, computed on first use

    def _cumulative(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Cached ``(cum0, tail0, dprefix0)``, each of shape (n + 1,).

        ``cum0[i] = P(X < x_i)`` (so ``cum0[i + 1] = F(x_i)``, ``cum0[n] = 1``),
        ``tail0[i] = P(X >= x_i)`` summed from the top (``tail0[n] = 0``), and
        ``dprefix0[i] = sum_{j < i} p_j (x_j - x_0)``, a sum of nonnegative terms.
        """
        if self._sums is None:
            atoms, probs = self._atoms, self._probs
            n = atoms.size
            cum0 = np.empty(n + 1)
            cum0[0] = 0.0
            np.cumsum(probs, out=cum0[1:])
            np.minimum(cum0, 1.0, out=cum0)
            cum0[n] = 1.0
            tail0 = np.empty(n + 1)
            tail0[n] = 0.0
            np.cumsum(probs[::-1], out=tail0[n - 1::-1])
            np.minimum(tail0, 1.0, out=tail0)
            tail0[0] = 1.0
            dprefix0 = np.empty(n + 1)
            dprefix0[0] = 0.0
            np.cumsum(probs * (atoms - atoms[0]), out=dprefix0[1:])
            for arr in (cum0, tail0, dprefix0):
                arr.flags.writeable = False
            object.__setattr__(self, "_sums", (cum0, tail0, dprefix0))
        return self._sums

    @classmethod
    def _make(cls, atoms, probs) -> "Distribution":
        """Build from arrays that are already valid (finite, nonnegative, summing to ~1)."""
        atoms = np.asarray(atoms, dtype=np.float64)
        if not atoms.flags.writeable:
            atoms = atoms.copy()  # _canonical works in place on the atoms
        law = object.__new__(cls)
        law._set(*_canonical(atoms, np.asarray(probs, dtype=np.float64)))
        return law

    def __setattr__(self, name, value):
        raise AttributeError("a Distribution is immutable; build a new one instead")

    def __delattr__(self, name):
        raise AttributeError("a Distribution is immutable")

    def __reduce__(self):
        return (type(self), (np.array(self._atoms), np.array(self._probs)))

    def __copy__(self):
        return self

    def __deepcopy__(self, memo):
        return self

    # ------------------------------------------------------------ attributes
    @property
    def atoms(self) -> np.ndarray:
        """Support points, shape (n,), strictly increasing, read-only."""
        return self._atoms.view()  # a view of a read-only array cannot be made writeable

    @property
    def probs(self) -> np.ndarray:
        """Probabilities of the atoms, shape (n,), positive, summing to 1, read-only."""
        return self._probs.view()

    def __len__(self) -> int:
        return self._atoms.size

    def __eq__(self, other):
        if not isinstance(other, Distribution):
            return NotImplemented
        return (np.array_equal(self._atoms, other._atoms)
                and np.array_equal(self._probs, other._probs))

    def __hash__(self):
        return hash((self._atoms.tobytes(), self._probs.tobytes()))

    def __repr__(self) -> str:
        def item(i):
            return f"{self._atoms[i]:.6g}: {self._probs[i]:.6g}"
        n = len(self)
        if n <= 6:
            body = ", ".join(item(i) for i in range(n))
        else:
            body = ", ".join([item(i) for i in range(3)] + ["..."] + [item(i) for i in range(n - 2, n)])
        return f"Distribution({n} atom{'s' if n > 1 else ''}, mean {self.mean():.6g}; {{{body}}})"

    # ------------------------------------------------------------ constructors
    @classmethod
    def point(cls, x) -> "Distribution":
        """The Dirac mass :math:`\\delta_x` at a finite real ``x``."""
        return cls._make([_real(x, "x")], [1.0])

    @classmethod
    def bernoulli(cls, p, low=0.0, high=1.0) -> "Distribution":
        """The two-point law :math:`(1-p)\\delta_{low} + p\\,\\delta_{high}`.

        ``p`` in [0, 1] is the probability of ``high``; ``low == high`` gives a point mass.
        """
        p = _probability(p, "p")
        return cls._make([_real(low, "low"), _real(high, "high")], [1.0 - p, p])

    @classmethod
    def uniform(cls, values) -> "Distribution":
        """The uniform law on a list of values, shape (n,); a repeated value gets its multiplicity."""
        values = _as_vector(values, "values")
        if values.size == 0:
            raise ValueError("uniform needs at least one value, but values is empty")
        return cls._make(values, np.full(values.size, 1.0 / values.size))

    @classmethod
    def from_samples(cls, x) -> "Distribution":
        """The empirical law :math:`\\frac1n \\sum_i \\delta_{x_i}` of samples ``x``, shape (n,)."""
        x = _as_vector(x, "samples")
        if x.size == 0:
            raise ValueError("from_samples needs at least one sample, but x is empty")
        values, counts = np.unique(x, return_counts=True)
        return cls._make(values, counts / x.size)

    @classmethod
    def poisson(cls, lam, tail=1e-12) -> "Distribution":
        """The Poisson law of mean ``lam``, truncated where its tail falls below ``tail``.

        The support is :math:`\\{0, \\dots, n\\}` where n is the smallest integer with
        :math:`P(X > n) <` ``tail``.  The tail mass :math:`P(X > n)` is added to the last
        atom n, so the result is exactly normalized; it is stochastically smaller than
        the Poisson law, its CDF differs from the true one only from n on and by less
        than ``tail``, and its mean falls short by :math:`E[(X - n)_+]`.

        For large ``lam`` the atoms whose probability underflows to 0 in float64 (far in
        the left tail, below :math:`e^{-800}`) are absent.

        Parameters
        ----------
        lam : float
            Mean, ``lam >= 0``; ``lam = 0`` gives the point mass at 0.
        tail : float
            Truncation level in (0, 1).
        """
        lam = _real(lam, "lam")
        if lam < 0:
            raise ValueError(f"lam must be nonnegative, got {lam!r}")
        tail = _real(tail, "tail")
        if not 0.0 < tail < 1.0:
            raise ValueError(f"tail must lie in (0, 1), got {tail!r}")
        if lam == 0.0:
            return cls.point(0.0)
        log_lam = math.log(lam)

        def log_chernoff(k: float) -> float:
            # log of exp(-lam) (e lam / k)^k, a bound on P(X >= k) for k > lam and on P(X <= k) for k < lam
            return -lam + k * (1.0 + log_lam - math.log(k))

        # Right end: the mass beyond `right` is below tail * e^-20 and may be ignored.
        step = math.sqrt(lam) + 1.0
        right = math.ceil(lam + step)
        while log_chernoff(right) > math.log(tail) - 20.0:
            step *= 2.0
            right = math.ceil(lam + step)
        # Left end: the mass below `left` is below e^-800, which is 0 in float64.
        step = math.sqrt(lam) + 1.0
        left = math.floor(lam - step)
        while left > 0 and log_chernoff(left) > -800.0:
            step *= 2.0
            left = math.floor(lam - step)
        left = max(left, 0)

        k = np.arange(left, right + 1, dtype=np.float64)
        log_ratio = np.empty(k.size)
        log_ratio[1:] = log_lam - np.log(k[1:])        # log P(k) / P(k - 1)
        pmf = _unimodal_pmf(log_ratio, int(math.floor(lam)) - left)
        beyond = np.empty(k.size)                      # beyond[i] = P(X > k[i]) within the window
        beyond[-1] = 0.0
        beyond[:-1] = np.cumsum(pmf[:0:-1])[::-1]
        last = int(np.argmax(beyond < tail))
        probs = pmf[: last + 1].copy()
        probs[last] += beyond[last]
        return cls._make(k[: last + 1], probs)

    @classmethod
    def binomial(cls, n, p) -> "Distribution":
        """The binomial law of ``n`` independent trials of success probability ``p``.

        Support :math:`\\{0, \\dots, n\\}` (atoms whose probability underflows to 0 are absent).
        """
        n = _nonneg_int(n, "n")
        p = _probability(p, "p")
        if n == 0 or p == 0.0:
            return cls.point(0.0)
        if p == 1.0:
            return cls.point(float(n))
        k = np.arange(n + 1, dtype=np.float64)
        log_ratio = np.empty(n + 1)
        log_ratio[1:] = np.log(n - k[1:] + 1.0) - np.log(k[1:]) + (math.log(p) - math.log1p(-p))
        mode = min(n, int(math.floor((n + 1) * p)))
        return cls._make(k, _unimodal_pmf(log_ratio, mode))

    @classmethod
    def mixture(cls, laws: Sequence["Distribution"], weights) -> "Distribution":
        """The mixture :math:`\\sum_j w_j \\nu_j` (as in :math:`\\nu^\\pi(\\mu) = \\sum_s \\mu(s) \\nu^\\pi(s)`).

        Parameters
        ----------
        laws : sequence of Distribution, length m
        weights : array_like, shape (m,)
            Nonnegative, summing to 1 within ``PROB_SUM_TOL``.
        """
        laws = list(laws)
        if not laws:
            raise ValueError("mixture needs at least one law, but laws is empty")
        for j, law in enumerate(laws):
            if not isinstance(law, Distribution):
                raise ValueError(f"laws[{j}] is not a Distribution but {type(law).__name__}")
        weights = _as_vector(weights, "weights")
        if weights.size != len(laws):
            raise ValueError(f"mixture got {len(laws)} laws but {weights.size} weights")
        if (weights < 0).any():
            j = int(np.argmax(weights < 0))
            raise ValueError(f"weights has a negative entry {float(weights[j])!r} at index {j}")
        total = float(weights.sum())
        if abs(total - 1.0) > PROB_SUM_TOL:
            raise ValueError(f"weights must sum to 1 (within {PROB_SUM_TOL:g}), but their sum is {total!r}")
        atoms = np.concatenate([law._atoms for law in laws])
        probs = np.concatenate([w * law._probs for w, law in zip(weights / total, laws)])
        return cls._make(atoms, probs)

    @classmethod
    def from_dict(cls, d: Mapping) -> "Distribution":
        """Inverse of :meth:`to_dict`: a mapping with lists ``"atoms"`` and ``"probs"``."""
        if not isinstance(d, Mapping):
            raise ValueError(f"from_dict needs a mapping with keys 'atoms' and 'probs', got {type(d).__name__}")
        missing = [key for key in ("atoms", "probs") if key not in d]
        if missing:
            raise ValueError(f"from_dict needs keys 'atoms' and 'probs'; missing {missing}")
        return cls(d["atoms"], d["probs"])

    def to_dict(self) -> dict:
        """``{"atoms": [...], "probs": [...]}`` with plain Python floats (JSON-ready, exact round trip)."""
        return {"atoms": self._atoms.tolist(), "probs": self._probs.tolist()}

    # ------------------------------------------------------------ operations
    def shift(self, c) -> "Distribution":
        """Law of :math:`X + c` (also ``law + c``)."""
        return self._make(self._atoms + _real(c, "c"), self._probs)

    def scale(self, c) -> "Distribution":
        """Law of :math:`c X` (also ``c * law``); ``c = 0`` gives the point mass at 0."""
        c = _real(c, "c")
        if c == 0.0:
            return self.point(0.0)
        return self._make(c * self._atoms, self._probs)

    def convolve(self, other: "Distribution") -> "Distribution":
        """Law of :math:`X + Y` for independent :math:`X \\sim` self, :math:`Y \\sim` other (also ``law + other``).

        All n*m pairwise sums are formed at once (outer sum), sorted with their
        probabilities (products) and merged; cost O(nm log(nm)), no Python loop.  When
        all atoms are integers the probabilities are accumulated on the integer range
        instead, without sorting.
        """
        if not isinstance(other, Distribution):
            raise ValueError(f"convolve needs a Distribution, got {type(other).__name__}")
        args = (self._atoms, self._probs, other._atoms, other._probs)
        law = _integer_convolution(*args)
        return self._make(*(law if law is not None else _sorted_outer_sum(*args)))

    def map(self, f: Callable[[np.ndarray], np.ndarray]) -> "Distribution":
        """Law of :math:`f(X)`; ``f`` is called once on the array of atoms, shape (n,) -> (n,)."""
        values = self._apply(f, "map")
        return self._make(values, self._probs)

    def _apply(self, f, what: str) -> np.ndarray:
        if not callable(f):
            raise ValueError(f"{what} needs a callable f, got {f!r}")
        try:
            values = np.array(f(self._atoms.view()), dtype=np.float64)  # a fresh copy
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{what}: f must return numbers for the array of atoms: {exc}") from None
        if values.ndim == 0:
            values = np.full(self._atoms.size, float(values))
        if values.shape != self._atoms.shape:
            raise ValueError(f"{what}: f must map the atoms, shape {self._atoms.shape}, to the same shape; "
                             f"got {values.shape}")
        bad = ~np.isfinite(values)
        if bad.any():
            i = int(np.argmax(bad))
            raise ValueError(f"{what}: f returned the non-finite value {float(values[i])!r} "
                             f"at atom {float(self._atoms[i])!r}")
        return values

    def sample(self, n, rng) -> np.ndarray:
        """``n`` independent draws by the inverse CDF, shape (n,).

        ``rng`` is a ``numpy.random.Generator`` or an integer seed.  A uniform U in [0, 1)
        is mapped to the first atom whose cumulative probability exceeds U.
        """
        n = _nonneg_int(n, "n")
        gen = as_generator(rng)
        u = gen.random(n)
        idx = np.searchsorted(self._cumulative()[0][1:], u, side="right")
        return self._atoms[np.minimum(idx, len(self) - 1)]

    def project(self, grid) -> "Distribution":
        """Mean-preserving projection onto an increasing grid :math:`g_0 < \\dots < g_{K-1}`.

        An atom x with :math:`g_j \\le x \\le g_{j+1}` sends the fraction
        :math:`w = (x - g_j) / (g_{j+1} - g_j)` of its mass to :math:`g_{j+1}` and
        :math:`1 - w` to :math:`g_j`; mass below :math:`g_0` goes to :math:`g_0`, mass above
        :math:`g_{K-1}` to :math:`g_{K-1}`.

        Error bound: when every atom lies in :math:`[g_0, g_{K-1}]`, the mean is preserved
        exactly (up to round-off) and the Wasserstein-1 distance to the original law is at
        most :math:`\\sum_i p_i\\, 2 w_i (1 - w_i) h_i \\le \\max_j h_j / 2`, with :math:`h_i`
        the spacing of the cell containing :math:`x_i` (moving mass :math:`1-w` by
        :math:`w h` and mass :math:`w` by :math:`(1-w) h` is a coupling).

        Parameters
        ----------
        grid : array_like, shape (K,)
            Strictly increasing, finite.  Grid points closer than the merge tolerance
            of the class become one atom of the result.

        Returns
        -------
        Distribution
            Supported by the grid points that receive mass.
        """
        grid = _as_vector(grid, "grid")
        if grid.size == 0:
            raise ValueError("project needs a nonempty grid, but grid is empty")
        if grid.size > 1 and not np.all(np.diff(grid) > 0):
            i = int(np.argmax(np.diff(grid) <= 0))
            raise ValueError(f"grid must be strictly increasing, but grid[{i + 1}] = {float(grid[i + 1])!r} "
                             f"<= grid[{i}] = {float(grid[i])!r}")
        K = grid.size
        if K == 1:
            return self.point(grid[0])
        x, p = self._atoms, self._probs
        j = np.clip(np.searchsorted(grid, x, side="right") - 1, 0, K - 2)
        w = np.clip((x - grid[j]) / (grid[j + 1] - grid[j]), 0.0, 1.0)
        mass = (np.bincount(j, weights=p * (1.0 - w), minlength=K)
                + np.bincount(j + 1, weights=p * w, minlength=K))
        return self._make(grid, mass)

    # arithmetic sugar
    def __add__(self, other):
        if isinstance(other, Distribution):
            return self.convolve(other)
        if isinstance(other, numbers.Real):
            return self.shift(other)
        return NotImplemented

    __radd__ = __add__

    def __sub__(self, other):
        if isinstance(other, Distribution):
            return self.convolve(other.scale(-1.0))
        if isinstance(other, numbers.Real):
            return self.shift(-_real(other, "c"))
        return NotImplemented

    def __rsub__(self, other):
        if isinstance(other, numbers.Real):
            return self.scale(-1.0).shift(other)
        return NotImplemented

    def __neg__(self):
        return self.scale(-1.0)

    def __mul__(self, other):
        if isinstance(other, numbers.Real):
            return self.scale(other)
        return NotImplemented

    __rmul__ = __mul__

    def __truediv__(self, other):
        if isinstance(other, numbers.Real):
            c = _real(other, "divisor")
            if c == 0.0:
                raise ValueError("cannot divide a Distribution by 0")
            return self.scale(1.0 / c)
        return NotImplemented

    # ------------------------------------------------------------ moments
    def mean(self) -> float:
        """:math:`E[X] = \\sum_i p_i x_i` (the value of Definition 1.17 when self is a return law)."""
        return _dot(self._probs, self._atoms)

    def var(self) -> float:
        """:math:`\\mathrm{Var}[X]`, computed around the mean."""
        d = self._atoms - self.mean()
        return max(_dot(self._probs, d * d), 0.0)

    def std(self) -> float:
        """Standard deviation :math:`\\sqrt{\\mathrm{Var}[X]}`."""
        return math.sqrt(self.var())

    def moment(self, k) -> float:
        """Raw moment :math:`E[X^k]` for an integer ``k >= 0``."""
        k = _nonneg_int(k, "k")
        return _dot(self._probs, self._atoms ** k)

    def min(self) -> float:
        """Smallest atom (the worst outcome)."""
        return float(self._atoms[0])

    def max(self) -> float:
        """Largest atom (the best outcome)."""
        return float(self._atoms[-1])

    def expected_utility(self, f: Callable[[np.ndarray], np.ndarray]) -> float:
        """:math:`\\int f\\,d\\nu = \\sum_i p_i f(x_i)`; ``f`` is vectorized, shape (n,) -> (n,)."""
        return _dot(self._probs, self._apply(f, "expected_utility"))

    # ------------------------------------------------------------ CDF and quantiles
    def cdf(self, x):
        """:math:`F(x) = P(X \\le x)`, vectorized: scalar in, float out; array in, same shape out."""
        x = _points(x, "x")
        return _scalar_or_array(self._cumulative()[0][np.searchsorted(self._atoms, x, side="right")], x)

    def prob_at_least(self, u):
        """:math:`P(X \\ge u)` (summed from the upper tail, accurate for small tails), vectorized."""
        u = _points(u, "u")
        return _scalar_or_array(self._cumulative()[1][np.searchsorted(self._atoms, u, side="left")], u)

    def _quantile_index(self, tau: np.ndarray) -> np.ndarray:
        # first i with P(X <= x_i) >= tau - QUANTILE_TOL
        idx = np.searchsorted(self._cumulative()[0][1:], tau - QUANTILE_TOL, side="left")
        return np.minimum(idx, len(self) - 1)

    def quantile(self, tau):
        """Lower generalized inverse :math:`F^{-1}(\\tau) = \\inf\\{x : F(x) \\ge \\tau\\}` (Proposition 1.2).

        Vectorized over ``tau`` in (0, 1]; ``quantile(1)`` is the largest atom.  A level
        exceeding a cumulative sum by less than ``QUANTILE_TOL`` counts as reached (guard
        against round-off in the cumulative sums).
        """
        tau = _levels(tau, "tau")
        return _scalar_or_array(self._atoms[self._quantile_index(tau)], tau)

    def value_at_risk(self, alpha):
        """Value at risk of gains at level ``alpha`` in (0, 1]: ``quantile(alpha)``."""
        alpha = _levels(alpha, "alpha")
        return _scalar_or_array(self._atoms[self._quantile_index(alpha)], alpha)

    def cvar(self, alpha):
        """Conditional value at risk of gains :math:`\\frac1\\alpha \\int_0^\\alpha F^{-1}(u)\\,du`.

        The mean of the worst ``alpha``-fraction of outcomes: with i the index of
        ``value_at_risk(alpha)``, the atoms below :math:`x_i` count fully and :math:`x_i`
        receives the remaining mass :math:`\\alpha - P(X < x_i)` (the atom is split).
        ``cvar(1)`` is the mean.  Vectorized over ``alpha`` in (0, 1].
        """
        alpha = _levels(alpha, "alpha")
        i = self._quantile_index(alpha)
        cum0, _, dprefix0 = self._cumulative()
        x0 = self._atoms[0]
        # offsets from the smallest atom are nonnegative: no cancellation in the prefix sums
        excess = (dprefix0[i] + (alpha - cum0[i]) * (self._atoms[i] - x0)) / alpha
        values = np.clip(x0 + excess, x0, np.minimum(self._atoms[i], self.mean()))
        values = np.where(alpha == 1.0, self.mean(), values)
        return _scalar_or_array(values, alpha)

    # ------------------------------------------------------------ exponential criteria
    def entropic(self, beta) -> float:
        """Entropic risk :math:`\\frac1\\beta \\log E[e^{\\beta X}]` (scalar ``beta``).

        ``beta < 0`` is risk-averse, ``beta > 0`` risk-seeking; ``beta = 0`` gives the mean,
        ``-inf`` the minimum and ``+inf`` the maximum.  Computed as a log-sum-exp around the
        extreme atom on the side of ``beta`` when :math:`|\\beta|` (max - min) > 1, and with
        ``expm1``/``log1p`` around the mean otherwise, so that it is accurate and free of
        overflow for any ``beta`` (tested up to :math:`|\\beta| = 10^3` and down to
        :math:`10^{-12}`).
        """
        beta = _real(beta, "beta", allow_inf=True)
        if beta == 0.0:
            return self.mean()
        if beta == -math.inf:
            return self.min()
        if beta == math.inf:
            return self.max()
        x, p = self._atoms, self._probs
        lo, hi = float(x[0]), float(x[-1])
        if abs(beta) * (hi - lo) > 1.0:
            ext = hi if beta > 0 else lo
            value = ext + math.log(_dot(p, np.exp(beta * (x - ext)))) / beta
        else:
            m = self.mean()
            value = m + math.log1p(_dot(p, np.expm1(beta * (x - m)))) / beta
        return min(max(value, lo), hi)

    def evar(self, alpha) -> float:
        """Entropic value at risk of gains, :math:`\\sup_{\\beta<0} [\\,\\text{entropic}(\\beta) - \\log(\\alpha)/\\beta\\,]`.

        With :math:`b = -\\beta > 0`, :math:`c = -\\log\\alpha` and :math:`Y = X - \\min X \\ge 0`,
        :math:`K(b) = \\log E[e^{-bY}]`, one has
        :math:`\\mathrm{EVaR} = \\min X - \\inf_{b>0} (K(b) + c)/b`.  The objective decreases
        then increases, with its minimum where :math:`g(b) = bK'(b) - K(b) = c`; g (the
        Kullback-Leibler divergence of the tilted law) increases from 0 to
        :math:`-\\log P(X = \\min X)`.  Hence EVaR is the minimum when
        :math:`\\alpha \\le P(X = \\min X)`, the mean when :math:`\\alpha = 1`, and otherwise
        the root is found by bisection in :math:`\\log b` down to float resolution.
        Scalar ``alpha`` in (0, 1].
        """
        alpha = float(_levels(alpha, "alpha"))
        if alpha == 1.0:
            return self.mean()
        x, p = self._atoms, self._probs
        if len(self) == 1 or alpha <= p[0]:
            return self.min()
        c = -math.log(alpha)
        y = x - x[0]
        y_max = float(y[-1])

        def log_mgf_and_gap(b: float) -> tuple[float, float]:
            # K(b) and g(b) = b K'(b) - K(b), with K'(b) = -(tilted mean of Y)
            if b * y_max <= 1.0:
                em = np.expm1(-b * y)           # accurate when every b y is small
                K = math.log1p(_dot(p, em))
                pe = p * (em + 1.0)
            else:
                pe = p * np.exp(-b * y)         # sum >= p[0] > 0: no underflow of the total
                K = math.log(float(pe.sum()))
            tilted_mean = _dot(pe, y) / float(pe.sum())
            return K, -b * tilted_mean - K

        # bracket the root: g(lo) < c <= g(hi), with hi = 2 lo
        lo = 1.0 / y_max
        if log_mgf_and_gap(lo)[1] < c:
            for _ in range(3000):
                hi = 2.0 * lo
                if log_mgf_and_gap(hi)[1] >= c:
                    break
                lo = hi
        else:
            hi = lo
            for _ in range(3000):
                lo = hi / 2.0
                if log_mgf_and_gap(lo)[1] < c:
                    break
                hi = lo
        for _ in range(200):
            mid = math.sqrt(lo) * math.sqrt(hi)
            if not lo < mid < hi:
                break
            if log_mgf_and_gap(mid)[1] < c:
                lo = mid
            else:
                hi = mid
        # any b gives a lower bound min X - (K(b) + c)/b of EVaR; keep the better end
        best = min((log_mgf_and_gap(b)[0] + c) / b for b in (lo, hi))
        return min(max(float(x[0]) - best, self.min()), self.mean())

    # ------------------------------------------------------------ distances
    def _cdfs_on_union(self, other: "Distribution", what: str):
        if not isinstance(other, Distribution):
            raise ValueError(f"{what} needs a Distribution, got {type(other).__name__}")
        z = np.union1d(self._atoms, other._atoms)
        return z, self.cdf(z), other.cdf(z)

    def wasserstein1(self, other: "Distribution") -> float:
        """Wasserstein-1 distance :math:`\\int |F(x) - G(x)|\\,dx` to another law."""
        z, F, G = self._cdfs_on_union(other, "wasserstein1")
        return _dot(np.abs(F[:-1] - G[:-1]), np.diff(z))

    def ks_distance(self, other: "Distribution") -> float:
        """Kolmogorov-Smirnov distance :math:`\\sup_x |F(x) - G(x)|` to another law."""
        z, F, G = self._cdfs_on_union(other, "ks_distance")
        return float(np.max(np.abs(F - G)))

    def allclose(self, other: "Distribution", atol=1e-9) -> bool:
        """Whether two laws agree up to moving atoms and probabilities a little.

        True when each CDF lies in the other's band:
        :math:`G(x) \\le F(x + \\epsilon_x) + \\epsilon` and :math:`F(x) \\le G(x + \\epsilon_x) + \\epsilon`
        for all x, with :math:`\\epsilon` = ``atol`` and
        :math:`\\epsilon_x` = ``atol * max(1, largest |atom| of both)``.  So atoms may differ by
        :math:`\\epsilon_x` and cumulative probabilities by :math:`\\epsilon`; an extra atom of
        probability below :math:`\\epsilon` is tolerated.  (A Levy-type distance; it suffices to
        check x at the atoms.)
        """
        if not isinstance(other, Distribution):
            raise ValueError(f"allclose needs a Distribution, got {type(other).__name__}")
        atol = _real(atol, "atol")
        if atol < 0:
            raise ValueError(f"atol must be nonnegative, got {atol!r}")
        scale = max(1.0, float(np.max(np.abs(self._atoms))), float(np.max(np.abs(other._atoms))))
        ex = atol * scale
        ok_1 = np.all(other.cdf(other._atoms) <= self.cdf(other._atoms + ex) + atol)
        ok_2 = np.all(self.cdf(self._atoms) <= other.cdf(self._atoms + ex) + atol)
        return bool(ok_1 and ok_2)
