"""Zonotopes <c, G> = {c + G xi : |xi|_inf <= 1} for the tube (Eq. 13)."""

from __future__ import annotations

import functools
import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from tubempc.errors import require

MAX_FACET_SUBSETS = 200_000  # beyond this many (n-1)-subsets of generators, no facets
DIRECT_FACET_SUBSETS = 2_000  # up to this many, `contains` uses the zonotope's own facets
SANDWICH_ORDER = 3.0  # [-] generators per dimension of `contains`' outer and inner zonotopes


@dataclass(frozen=True, eq=False)
class Zonotope:
    """Centre `c` (n,) and generators `G` (n, m); arrays are read-only."""

    c: np.ndarray
    G: np.ndarray

    def __post_init__(self) -> None:
        c = np.array(self.c, dtype=np.float64).reshape(-1)
        G = np.array(self.G, dtype=np.float64).reshape(c.size, -1)
        require(bool(np.isfinite(c).all() and np.isfinite(G).all()), "zonotope",
                "centre and generators must be finite")
        c.setflags(write=False)
        G.setflags(write=False)
        object.__setattr__(self, "c", c)
        object.__setattr__(self, "G", G)

    @classmethod
    def box(cls, half_widths: Sequence[float], centre: Sequence[float] | None = None) -> Zonotope:
        """The axis-aligned box {|x - centre| <= half_widths} = <centre, diag(half_widths)>."""
        h = np.asarray(half_widths, dtype=np.float64)
        require(bool((h >= 0).all()), "half_widths", "must be non-negative")
        c = np.zeros(h.size) if centre is None else np.asarray(centre, dtype=np.float64)
        return cls(c, np.diag(h))

    @property
    def dim(self) -> int:
        """State dimension n."""
        return self.c.size

    def linear_map(self, M: np.ndarray) -> Zonotope:
        """M Z = <M c, M G>."""
        M = np.atleast_2d(np.asarray(M, dtype=np.float64))
        return Zonotope(M @ self.c, M @ self.G)

    def minkowski_sum(self, other: Zonotope) -> Zonotope:
        """Z1 (+) Z2 = <c1 + c2, [G1 G2]>."""
        require(other.dim == self.dim, "other", f"dimension {other.dim} != {self.dim}")
        return Zonotope(self.c + other.c, np.hstack((self.G, other.G)))

    def support(self, a: np.ndarray) -> float:
        """h(a) = max_{x in Z} a^T x = a^T c + ||G^T a||_1."""
        a = np.asarray(a, dtype=np.float64)
        return float(a @ self.c + np.abs(self.G.T @ a).sum())

    def interval_hull(self) -> tuple[np.ndarray, np.ndarray]:
        """Smallest enclosing box: c -+ sum_j |G_j|, as (lower, upper)."""
        r = np.abs(self.G).sum(axis=1)
        return self.c - r, self.c + r

    @functools.cached_property
    def facets(self) -> tuple[np.ndarray, np.ndarray] | None:
        """(V (k, n), h (k,)) with Z = {x : |V (x - c)| <= h}, or None when Z is not
        full-dimensional or has more than MAX_FACET_SUBSETS candidate facets.

        A facet of a full-dimensional zonotope is parallel to n - 1 independent generators:
        its unit normal is their generalised cross product (signed (n-1)-minors) and its offset
        the support ||G^T v||_1 (Althoff, Stursberg and Buss 2010)."""
        n, m = self.G.shape
        if n < 2 or m < n or math.comb(m, n - 1) > MAX_FACET_SUBSETS:
            return None
        if np.linalg.matrix_rank(self.G) < n:
            return None
        M = self.G[:, _subsets(m, n - 1)].transpose(1, 0, 2)  # (k, n, n-1)
        V = np.empty((M.shape[0], n))
        for i in range(n):
            V[:, i] = (-1.0) ** i * _det(np.delete(M, i, axis=1))
        norm = np.linalg.norm(V, axis=1)
        keep = norm > 1e-12 * max(float(norm.max()), 1e-300)  # drop dependent subsets
        V = V[keep] / norm[keep, None]
        h = np.abs(V @ self.G).sum(axis=1)
        V.setflags(write=False)
        h.setflags(write=False)
        return V, h

    def contains(self, points: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        """Membership of points (k, n) in the zonotope scaled by 1 + tol about c; (k,) bool.

        Exact. With few generators, the facet inequalities (`facets`). With many, a sandwich
        decides most points: outside the interval hull or the enclosing `reduce` is outside,
        inside the enclosed `inner` is inside; an LP feasibility test per point decides the
        rest (and every point of a zonotope that is not full-dimensional)."""
        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        require(bool(np.isfinite(pts).all()), "points", "must be finite")
        n, m = self.G.shape
        if n >= 2 and math.comb(m, n - 1) <= DIRECT_FACET_SUBSETS:
            facets = self.facets
            if facets is not None:
                return _inside(facets, pts - self.c, tol)
            return self.contains_by_lp(pts, tol)
        lo, hi = self.interval_hull()
        slack = tol * (hi - lo) / 2.0
        out = np.zeros(len(pts), dtype=bool)
        undecided = ((pts >= lo - slack) & (pts <= hi + slack)).all(axis=1)
        outer, inner = self._sandwich
        idx = np.flatnonzero(undecided)
        if outer is not None:  # outside an enclosing zonotope: outside
            undecided[idx[~_inside(outer, pts[idx] - self.c, tol)]] = False
            idx = np.flatnonzero(undecided)
        if inner is not None:  # inside an enclosed zonotope: inside
            held = idx[_inside(inner, pts[idx] - self.c, tol)]
            out[held] = True
            undecided[held] = False
        if undecided.any():
            out[undecided] = self.contains_by_lp(pts[undecided], tol)
        return out

    @functools.cached_property
    def _sandwich(self) -> tuple[tuple[np.ndarray, np.ndarray] | None,
                                 tuple[np.ndarray, np.ndarray] | None]:
        """An enclosing polytope and the facets of an enclosed zonotope (`inner`), as
        (V, h) about c. The enclosing one takes the facet normals of `reduce` and `inner` with
        this zonotope's own support along them (a supporting half-space per normal)."""
        outer, inner = self.reduce(SANDWICH_ORDER).facets, self.inner(SANDWICH_ORDER).facets
        normals = [f[0] for f in (outer, inner) if f is not None]
        if not normals:
            return None, inner
        V = np.vstack(normals)
        h = np.abs(V @ self.G).sum(axis=1)
        return (V, h), inner

    def contains_by_lp(self, points: np.ndarray, tol: float = 1e-9) -> np.ndarray:
        """`contains` by an LP feasibility test per point (the reference of the facet test)."""
        from scipy.optimize import linprog

        pts = np.atleast_2d(np.asarray(points, dtype=np.float64))
        m = self.G.shape[1]
        out = np.empty(len(pts), dtype=bool)
        for i, p in enumerate(pts):
            res = linprog(np.zeros(m), A_eq=self.G, b_eq=p - self.c,
                          bounds=[(-1 - tol, 1 + tol)] * m, method="highs",
                          options={"presolve": False})  # presolve, merging duplicate
            # generators, declares vertices of such zonotopes infeasible (HiGHS of scipy 1.17)
            out[i] = res.status == 0
        return out

    def reduce(self, order: float) -> Zonotope:
        """An enclosing zonotope with at most `order * n` generators (Girard 2005): keep the
        largest generators (by ||g||_1 - ||g||_inf) and box the rest. For plotting, storage and
        the quick reject of `contains`; the tightening never uses it (it is more
        conservative)."""
        n, m = self.G.shape
        keep = int(np.floor(order * n)) - n
        require(keep >= 0, "order", f"must be >= 1, got {order}")
        if m <= keep + n:
            return self
        score = np.abs(self.G).sum(axis=0) - np.abs(self.G).max(axis=0)
        idx = np.argsort(-score, kind="stable")
        kept, boxed = self.G[:, idx[:keep]], self.G[:, idx[keep:]]
        return Zonotope(self.c, np.hstack((kept, np.diag(np.abs(boxed).sum(axis=1)))))


    def inner(self, order: float) -> Zonotope:
        """An enclosed zonotope with at most `order * n` generators: the largest (as in
        `reduce`) kept, each of the others added, sign-aligned, to the kept one it is most
        parallel to. Enclosed: the new generators are G T with every row of T of 1-norm 1."""
        n, m = self.G.shape
        keep = max(int(np.floor(order * n)), 1)
        if m <= keep:
            return self
        score = np.abs(self.G).sum(axis=0) - np.abs(self.G).max(axis=0)
        idx = np.argsort(-score, kind="stable")
        kept, rest = self.G[:, idx[:keep]].copy(), self.G[:, idx[keep:]]
        unit = kept / np.maximum(np.linalg.norm(kept, axis=0), 1e-300)
        cos = unit.T @ rest  # (keep, m - keep): |cos| times |g_r|
        best = np.argmax(np.abs(cos), axis=0)
        sign = np.sign(cos[best, np.arange(rest.shape[1])])
        sign[sign == 0] = 1.0
        np.add.at(kept.T, best, (rest * sign).T)
        return Zonotope(self.c, kept)


def box_tube_support(A_K_powers: Sequence[np.ndarray], w_bar: np.ndarray, a: np.ndarray
                     ) -> float:
    """Exact support of (+)_j A_K^j W for the box W = <0, diag(w_bar)>, Eq. (13):
    h(a) = sum_j ||diag(w_bar) (A_K^j)^T a||_1."""
    w = np.asarray(w_bar, dtype=np.float64)
    return float(sum(np.abs(w * (P.T @ a)).sum() for P in A_K_powers))


def _inside(facets: tuple[np.ndarray, np.ndarray], d: np.ndarray, tol: float) -> np.ndarray:
    """|V d| <= (1 + tol) h row by row, for offsets d (k, n) from the centre; (k,) bool."""
    V, h = facets
    return (np.abs(d @ V.T) <= (1.0 + tol) * h).all(axis=1)


@functools.lru_cache(maxsize=64)
def _subsets(m: int, k: int) -> np.ndarray:
    """All k-subsets of range(m) in lexicographic order, (C(m, k), k); read-only."""
    out = np.array(list(itertools.combinations(range(m), k)), dtype=np.intp).reshape(-1, k)
    out.setflags(write=False)
    return out


def _det(M: np.ndarray) -> np.ndarray:
    """Determinants of a stack of square matrices (k, d, d); closed form for d <= 3."""
    d = M.shape[-1]
    if d == 1:
        return M[:, 0, 0]
    if d == 2:
        return M[:, 0, 0] * M[:, 1, 1] - M[:, 0, 1] * M[:, 1, 0]
    if d == 3:
        a, b, c = M[:, 0, 0], M[:, 0, 1], M[:, 0, 2]
        e, f, g = M[:, 1, 0], M[:, 1, 1], M[:, 1, 2]
        h, i, j = M[:, 2, 0], M[:, 2, 1], M[:, 2, 2]
        return a * (f * j - g * i) - b * (e * j - g * h) + c * (e * i - f * h)
    return np.linalg.det(M)
