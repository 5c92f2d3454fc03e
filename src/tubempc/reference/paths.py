"""Reference paths sampled along arc length, and exact projection of a point onto them.

A `Path` is a dense table (spacing about `DEFAULT_DS`) of arc length `s`, world position `x`, `y`
(ISO axes: x forward, y left), unwrapped tangent heading `psi` and signed curvature `kappa`
(positive = turning left). Between samples every quantity is interpolated linearly; beyond the
ends the path continues as a straight line along the end tangent (heading constant, curvature 0).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np

from tubempc.errors import InvalidInputError, require

_FloatOrArray = TypeVar("_FloatOrArray", float, np.ndarray)  # an elementwise helper's argument

DEFAULT_DS = 0.05  # [m] largest sample spacing of the constructors
HINT_WINDOW = 20.0  # [m] half-width of the arc-length window searched around a hint
_NEWTON_ITERATIONS = 8  # Newton steps per segment; 2-3 reach machine precision
_NEWTON_TOL = 1e-13  # [-] step in the segment parameter u at which Newton stops
_GAUSS_NODES, _GAUSS_WEIGHTS = np.polynomial.legendre.leggauss(5)  # on [-1, 1]


def _readonly(values: np.ndarray) -> np.ndarray:
    out = np.array(values, dtype=float)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False, repr=False)
class Path:
    """A planar path as a table over arc length; all arrays are `(n,)`, read-only, n >= 2.

    `s` [m] starts at 0 and is strictly increasing (spacing need not be uniform); `x`, `y` [m]
    world position; `psi` [rad] tangent heading, continuous (unwrapped); `kappa` [1/m] signed
    curvature.
    """

    s: np.ndarray
    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray
    kappa: np.ndarray
    name: str = "path"
    # Built once for the per-step projection: positions as x + iy, and the columns s, x, y,
    # psi, kappa as lists (fast scalar access). Segment i joins samples i and i + 1.
    _z: np.ndarray = field(init=False)  # (n,) complex
    _rows: tuple[list[float], ...] = field(init=False)

    def __post_init__(self) -> None:
        arrays = {}
        for key in ("s", "x", "y", "psi", "kappa"):
            value = np.asarray(getattr(self, key), dtype=float)
            require(value.ndim == 1, key, f"must be 1-D, got shape {value.shape}")
            require(bool(np.all(np.isfinite(value))), key, "must be finite")
            arrays[key] = _readonly(value)
        n = arrays["s"].size
        require(n >= 2, "s", f"needs at least 2 samples, got {n}")
        for key in ("x", "y", "psi", "kappa"):
            require(arrays[key].size == n, key, f"has {arrays[key].size} samples, s has {n}")
        s = arrays["s"]
        require(s[0] == 0.0, "s", f"must start at 0, got {s[0]}")
        require(bool(np.all(np.diff(s) > 0.0)), "s", "must be strictly increasing")
        require(bool(np.all(np.abs(np.diff(arrays["psi"])) < math.pi / 2)), "psi",
                "jumps by more than pi/2 between samples; it must be unwrapped")
        require(isinstance(self.name, str), "name", "must be a string")
        for key, value in arrays.items():
            object.__setattr__(self, key, value)
        z = arrays["x"] + 1j * arrays["y"]
        require(bool(np.all(np.diff(z) != 0.0)), "x, y", "consecutive samples must not coincide")
        z.setflags(write=False)
        object.__setattr__(self, "_z", z)
        object.__setattr__(self, "_rows", tuple(arrays[k].tolist() for k in
                                                ("s", "x", "y", "psi", "kappa")))

    def __repr__(self) -> str:
        return f"Path(name={self.name!r}, length={self.length:.3f} m, samples={self.s.size})"

    @property
    def length(self) -> float:
        """Arc length of the table [m]."""
        return float(self.s[-1])

    def position(self, s: float | np.ndarray) -> np.ndarray:
        """World position [m] at arc length `s` [m]; shape `s.shape + (2,)`."""
        s = np.asarray(s, dtype=float)
        before = np.minimum(s, 0.0)  # [m] distance travelled on the start extension (<= 0)
        after = np.maximum(s - self.length, 0.0)  # [m] distance on the end extension (>= 0)
        psi0, psi1 = self.psi[0], self.psi[-1]
        x = np.interp(s, self.s, self.x) + before * math.cos(psi0) + after * math.cos(psi1)
        y = np.interp(s, self.s, self.y) + before * math.sin(psi0) + after * math.sin(psi1)
        return np.stack([x, y], axis=-1)

    def heading(self, s: float | np.ndarray) -> float | np.ndarray:
        """Tangent heading [rad] at arc length `s` [m], same shape as `s`."""
        if isinstance(s, float | int):
            psi = self._rows[3]
            return self._interp_scalar(psi, float(s), psi[0], psi[-1])
        return np.interp(s, self.s, self.psi)

    def curvature(self, s: float | np.ndarray) -> float | np.ndarray:
        """Signed curvature [1/m] at arc length `s` [m] (0 beyond the ends), same shape as `s`."""
        if isinstance(s, float | int):
            return self._interp_scalar(self._rows[4], float(s), 0.0, 0.0)
        return np.interp(s, self.s, self.kappa, left=0.0, right=0.0)

    def _interp_scalar(self, values: list[float], s: float, left: float, right: float) -> float:
        """`np.interp(s, self.s, values, left, right)` for one float, without numpy overhead."""
        s_tab = self._rows[0]
        k = bisect.bisect_right(s_tab, s) - 1
        if k < 0:
            return left
        if k >= len(s_tab) - 1:
            return values[-1] if s == s_tab[-1] else right
        w = (s - s_tab[k]) / (s_tab[k + 1] - s_tab[k])
        return values[k] + w * (values[k + 1] - values[k])

    def project(self, point: np.ndarray | tuple[float, float],
                s_hint: float | None = None) -> tuple[float, float]:
        """Arc length s* [m] and signed lateral offset d [m] (positive = left) of `point` `(2,)`.

        s* solves (point - position(s*)) . t(s*) = 0 with t = (cos psi, sin psi), so that
        point = position(s*) + d n(s*), n = (-sin psi, cos psi), holds exactly for
        |d| < 1 / (2 max|kappa|). The nearest sample is found first (within +-`HINT_WINDOW` of
        `s_hint` if given, globally if not or if the window's nearest lies on its border), then
        Newton's method on the segments next to it, with the heading-interpolated normal, gives
        the exact s*. Points beyond the ends project onto the straight extensions (s* < 0 or
        s* > length) when those are nearer than any sample.
        """
        try:
            px, py = point
            px, py = float(px), float(py)
        except (TypeError, ValueError) as err:
            raise InvalidInputError(f"point: must be two numbers (x, y), got {point!r}") from err
        require(math.isfinite(px) and math.isfinite(py), "point", "must be finite")
        s_tab = self._rows[0]
        n = len(s_tab)
        lo, hi = 0, n
        if s_hint is not None:
            s_hint = float(s_hint)
            require(math.isfinite(s_hint), "s_hint", "must be finite or None")
            lo = min(max(bisect.bisect_left(s_tab, s_hint - HINT_WINDOW) - 1, 0), n - 1)
            hi = max(min(bisect.bisect_right(s_tab, s_hint + HINT_WINDOW) + 1, n), lo + 1)
        k, dist = self._nearest_sample(px, py, lo, hi)
        if (k == lo and lo > 0) or (k == hi - 1 and hi < n):
            lo, hi = 0, n
            k, dist = self._nearest_sample(px, py, lo, hi)
        extension = None  # (s*, d) on a straight extension nearer than every sample
        if lo == 0:
            s_ext, d_ext = self._on_extension(px, py, 0)
            if s_ext < 0.0 and abs(d_ext) < dist:
                extension, dist = (s_ext, d_ext), abs(d_ext)
        if hi == n:
            s_ext, d_ext = self._on_extension(px, py, n - 1)
            if s_ext > s_tab[-1] and abs(d_ext) < dist:
                extension = (s_ext, d_ext)
        return self._refine(px, py, min(k, n - 2)) if extension is None else extension

    def _nearest_sample(self, px: float, py: float, lo: int, hi: int) -> tuple[int, float]:
        """Index in [lo, hi) of the sample closest to (px, py), and its distance [m]."""
        dist = np.abs(self._z[lo:hi] - complex(px, py))
        k = int(dist.argmin())
        return lo + k, float(dist[k])

    def _refine(self, px: float, py: float, i: int) -> tuple[float, float]:
        """Solve g(u) = (p - pos(u)) . t(u) = 0 by Newton on segment i, walking to neighbours.

        g is continuous in s and decreasing for |d| < 1/(2|kappa|), so from the segment at the
        nearest sample the walk is short and monotone. Outside that range (g not decreasing, or
        the walk turning back) the segment's Newton point, clamped to the segment, is returned.
        """
        s_tab, x_tab, y_tab, psi_tab, _ = self._rows
        n_seg = len(s_tab) - 1
        last_move = 0
        while True:
            x0, y0, psi0 = x_tab[i], y_tab[i], psi_tab[i]
            cx, cy = x_tab[i + 1] - x0, y_tab[i + 1] - y0
            dpsi = psi_tab[i + 1] - psi0
            u = ((px - x0) * cx + (py - y0) * cy) / (cx * cx + cy * cy)  # chord projection
            for _ in range(_NEWTON_ITERATIONS):
                psi = psi0 + u * dpsi
                c, sn = math.cos(psi), math.sin(psi)
                rx, ry = px - x0 - u * cx, py - y0 - u * cy
                g = rx * c + ry * sn
                dg = -(cx * c + cy * sn) + dpsi * (ry * c - rx * sn)
                if dg >= 0.0:
                    break
                step = g / dg
                u -= step
                if abs(step) < _NEWTON_TOL:
                    break
            move = -1 if (u < 0.0 and i > 0) else 1 if (u > 1.0 and i < n_seg - 1) else 0
            if move == 0:
                break
            if move == -last_move:
                u = min(max(u, 0.0), 1.0)
                break
            i += move
            last_move = move
        if u < 0.0:  # on the straight extension before the start
            return self._on_extension(px, py, 0)
        if u > 1.0:  # on the straight extension after the end
            return self._on_extension(px, py, n_seg)
        psi = psi0 + u * dpsi
        d = (py - y0 - u * cy) * math.cos(psi) - (px - x0 - u * cx) * math.sin(psi)
        return s_tab[i] + u * (s_tab[i + 1] - s_tab[i]), d

    def _on_extension(self, px: float, py: float, k: int) -> tuple[float, float]:
        """Projection onto the straight line through sample k along its tangent."""
        s_tab, x_tab, y_tab, psi_tab, _ = self._rows
        c, sn = math.cos(psi_tab[k]), math.sin(psi_tab[k])
        rx, ry = px - x_tab[k], py - y_tab[k]
        return s_tab[k] + rx * c + ry * sn, ry * c - rx * sn


def _check_finite(value: float, name: str) -> float:
    value = float(value)
    require(math.isfinite(value), name, f"must be finite, got {value}")
    return value


def _check_positive(value: float, name: str) -> float:
    value = _check_finite(value, name)
    require(value > 0.0, name, f"must be > 0, got {value}")
    return value


def _check_nonnegative(value: float, name: str) -> float:
    value = _check_finite(value, name)
    require(value >= 0.0, name, f"must be >= 0, got {value}")
    return value


def _check_nonzero(value: float, name: str) -> float:
    value = _check_finite(value, name)
    require(value != 0.0, name, "must be nonzero")
    return value


def _piecewise_grid(lengths: list[float], ds: float) -> np.ndarray:
    """Grid from 0 over consecutive pieces of `lengths` [m], spacing <= ds, hitting every joint."""
    grid = [np.zeros(1)]
    start = 0.0
    for length in lengths:
        if length > 0.0:
            n = math.ceil(length / ds)
            grid.append(start + np.linspace(0.0, length, n + 1)[1:])
            start += length
    return np.concatenate(grid)


def path_from_curvature(s_grid: np.ndarray, kappa: np.ndarray, x0: float = 0.0, y0: float = 0.0,
                        psi0: float = 0.0, name: str = "path") -> Path:
    """Path whose curvature is `kappa` [1/m] `(n,)` on `s_grid` [m] `(n,)`, linear in between.

    Heading is the trapezoid integral of kappa (exact for piecewise-linear kappa); position
    integrates (cos psi, sin psi) per segment with Simpson's rule on the exact quadratic
    heading, so the position error is O(ds^4 kappa^4) per metre.
    """
    s = np.asarray(s_grid, dtype=float)
    k = np.asarray(kappa, dtype=float)
    require(s.ndim == 1 and s.size >= 2, "s_grid", f"must be 1-D with >= 2 samples, got {s.shape}")
    require(k.shape == s.shape, "kappa", f"must have the shape of s_grid {s.shape}, got {k.shape}")
    require(bool(np.all(np.isfinite(s))), "s_grid", "must be finite")
    require(bool(np.all(np.isfinite(k))), "kappa", "must be finite")
    require(s[0] == 0.0, "s_grid", f"must start at 0, got {s[0]}")
    require(bool(np.all(np.diff(s) > 0.0)), "s_grid", "must be strictly increasing")
    x0, y0 = _check_finite(x0, "x0"), _check_finite(y0, "y0")
    psi0 = _check_finite(psi0, "psi0")
    h = np.diff(s)
    psi = psi0 + np.concatenate([[0.0], np.cumsum(0.5 * h * (k[:-1] + k[1:]))])
    psi_mid = psi[:-1] + 0.5 * h * k[:-1] + 0.125 * h * (k[1:] - k[:-1])
    x, y = _integrate_position(s, psi, psi_mid, x0, y0)
    return Path(s=s, x=x, y=y, psi=psi, kappa=k, name=name)


def _integrate_position(s: np.ndarray, psi: np.ndarray, psi_mid: np.ndarray, x0: float,
                        y0: float) -> tuple[np.ndarray, np.ndarray]:
    """x, y [m] `(n,)` integrating (cos psi, sin psi) over s with Simpson's rule per segment.

    `psi` `(n,)` is the heading at the samples, `psi_mid` `(n-1,)` at the segment midpoints.
    """
    h = np.diff(s)
    dx = h / 6.0 * (np.cos(psi[:-1]) + 4.0 * np.cos(psi_mid) + np.cos(psi[1:]))
    dy = h / 6.0 * (np.sin(psi[:-1]) + 4.0 * np.sin(psi_mid) + np.sin(psi[1:]))
    return x0 + np.concatenate([[0.0], np.cumsum(dx)]), y0 + np.concatenate([[0.0], np.cumsum(dy)])


def straight(length: float, name: str = "straight", ds: float = DEFAULT_DS) -> Path:
    """Straight line of `length` [m] from the origin along +x."""
    length = _check_positive(length, "length")
    ds = _check_positive(ds, "ds")
    s = _piecewise_grid([length], ds)
    zeros = np.zeros_like(s)
    return Path(s=s, x=s, y=zeros, psi=zeros, kappa=zeros, name=name)


def circle(radius: float, arc_length: float, lead_in: float = 0.0, name: str = "circle",
           ds: float = DEFAULT_DS) -> Path:
    """Straight `lead_in` [m] along +x, then an arc of `arc_length` [m] and signed `radius` [m].

    radius > 0 turns left, radius < 0 right. Positions are closed form; the sample at the joint
    belongs to the arc (curvature 1/radius).
    """
    radius = _check_nonzero(radius, "radius")
    arc_length = _check_positive(arc_length, "arc_length")
    lead_in = _check_nonnegative(lead_in, "lead_in")
    ds = _check_positive(ds, "ds")
    s = _piecewise_grid([lead_in, arc_length], ds)
    theta = np.maximum(s - lead_in, 0.0) / radius  # [rad] heading turned on the arc
    on_arc = s >= lead_in
    x = np.where(on_arc, lead_in + radius * np.sin(theta), s)
    y = radius * (1.0 - np.cos(theta))
    kappa = np.where(on_arc, 1.0 / radius, 0.0)
    return Path(s=s, x=x, y=y, psi=theta, kappa=kappa, name=name)


def s_curve(peak_curvature: float, wavelength: float, lead_in: float, lead_out: float,
            name: str = "s_curve", ds: float = DEFAULT_DS) -> Path:
    """Straights around one period of kappa(s') = peak sin(2 pi s' / wavelength) [1/m].

    s' [m] is the arc length after the lead-in; a positive peak turns left first. Curvature is
    continuous and the path leaves parallel to how it entered. Heading is the closed-form
    integral peak wavelength / (2 pi) (1 - cos(2 pi s' / wavelength)); position integrates it
    with Simpson's rule per segment.
    """
    peak_curvature = _check_nonzero(peak_curvature, "peak_curvature")
    wavelength = _check_positive(wavelength, "wavelength")
    lead_in = _check_nonnegative(lead_in, "lead_in")
    lead_out = _check_nonnegative(lead_out, "lead_out")
    ds = _check_positive(ds, "ds")
    s = _piecewise_grid([lead_in, wavelength, lead_out], ds)
    omega = 2.0 * math.pi / wavelength  # [rad/m]

    def phase(s: np.ndarray) -> np.ndarray:  # [rad]
        return omega * np.clip(s - lead_in, 0.0, wavelength)

    def heading(s: np.ndarray) -> np.ndarray:
        return peak_curvature / omega * (1.0 - np.cos(phase(s)))

    kappa = peak_curvature * np.sin(phase(s))
    psi = heading(s)
    x, y = _integrate_position(s, psi, heading(0.5 * (s[:-1] + s[1:])), 0.0, 0.0)
    return Path(s=s, x=x, y=y, psi=psi, kappa=kappa, name=name)


def _smoothstep(t: _FloatOrArray) -> tuple[_FloatOrArray, _FloatOrArray, _FloatOrArray]:
    """Quintic smoothstep S(t) = 6t^5 - 15t^4 + 10t^3 and its first two derivatives."""
    S = t**3 * (10.0 - 15.0 * t + 6.0 * t**2)
    dS = 30.0 * t**2 * (1.0 - t) ** 2
    ddS = 60.0 * t * (1.0 - t) * (1.0 - 2.0 * t)
    return S, dS, ddS


def double_lane_change(lane_change_length: float, hold_length: float, lead_in: float,
                       lead_out: float, offset: float = 3.5, name: str = "double_lane_change",
                       ds: float = DEFAULT_DS) -> Path:
    """Double lane change y(x) [m] along world x, from the origin heading +x.

    Pieces along x [m]: `lead_in` at y = 0; a quintic-smoothstep change to y = `offset` over
    `lane_change_length`; `hold_length` at y = offset; the same change back; `lead_out` at y = 0.
    Curvature is continuous (C^2) and zero at the joints. Samples are uniform in x (spacing
    <= ds); s integrates sqrt(1 + y'^2) per interval with 5-point Gauss-Legendre, heading is
    atan(y') and curvature y'' / (1 + y'^2)^1.5 from the analytic derivatives.
    """
    L = _check_positive(lane_change_length, "lane_change_length")
    hold_length = _check_nonnegative(hold_length, "hold_length")
    lead_in = _check_nonnegative(lead_in, "lead_in")
    lead_out = _check_nonnegative(lead_out, "lead_out")
    offset = _check_nonzero(offset, "offset")
    ds = _check_positive(ds, "ds")
    starts = (lead_in, lead_in + L + hold_length)  # [m] x where the two changes begin

    def lateral(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        S1, dS1, ddS1 = _smoothstep(np.clip((x - starts[0]) / L, 0.0, 1.0))
        S2, dS2, ddS2 = _smoothstep(np.clip((x - starts[1]) / L, 0.0, 1.0))
        return offset * (S1 - S2), offset / L * (dS1 - dS2), offset / L**2 * (ddS1 - ddS2)

    x = _piecewise_grid([lead_in, L, hold_length, L, lead_out], ds)
    y, dy, ddy = lateral(x)
    h = np.diff(x)
    nodes = x[:-1, None] + 0.5 * h[:, None] * (1.0 + _GAUSS_NODES)  # (n-1, 5)
    slope = lateral(nodes)[1]
    ds_seg = 0.5 * h * (np.sqrt(1.0 + slope**2) @ _GAUSS_WEIGHTS)
    s = np.concatenate([[0.0], np.cumsum(ds_seg)])
    return Path(s=s, x=x, y=y, psi=np.arctan(dy), kappa=ddy / (1.0 + dy**2) ** 1.5, name=name)


def _lane_change_peak_curvature(L: float, offset: float) -> float:
    """max |kappa| [1/m] of one quintic lane change of lateral `offset` [m] over `L` [m] of x."""
    a, b = offset / L**2, offset / L  # y'' = a S'', y' = b S'

    def dkappa(t: float) -> float:  # numerator of d kappa / dt (up to a positive factor)
        _, dS, ddS = _smoothstep(t)
        dddS = 60.0 * (1.0 - 6.0 * t + 6.0 * t * t)
        return dddS * (1.0 + (b * dS) ** 2) - 3.0 * b**2 * dS * ddS**2

    t_flat = (3.0 - math.sqrt(3.0)) / 6.0  # argmax |S''|; the slope factor moves it left
    t_peak = _bisect(dkappa, 0.0, t_flat, 1e-15)
    _, dS, ddS = _smoothstep(t_peak)
    return float(a * ddS / (1.0 + (b * dS) ** 2) ** 1.5)


def lane_change_length_for(v_x: float, a_lat_peak: float, offset: float = 3.5) -> float:
    """Lane-change length [m] along x at which v_x^2 max|kappa| equals `a_lat_peak` [m/s^2].

    Uses the true curvature y'' / (1 + y'^2)^1.5 of the quintic lane change of `offset` [m] at
    speed `v_x` [m/s]; the small-slope length sqrt(|offset| 10/sqrt(3) v_x^2 / a_lat_peak) starts
    the bracket.
    """
    v_x = _check_positive(v_x, "v_x")
    a_lat_peak = _check_positive(a_lat_peak, "a_lat_peak")
    offset = abs(_check_nonzero(offset, "offset"))

    def excess(L: float) -> float:
        return v_x**2 * _lane_change_peak_curvature(L, offset) - a_lat_peak

    hi = math.sqrt(offset * 10.0 / math.sqrt(3.0) * v_x**2 / a_lat_peak)  # excess(hi) <= 0
    lo = 0.5 * hi
    while excess(lo) < 0.0:
        lo *= 0.5
    return _bisect(excess, lo, hi, 1e-13)


def _bisect(f: Callable[[float], float], lo: float, hi: float, xtol: float) -> float:
    """The root of `f` in [lo, hi] (where f changes sign) by bisection to within
    `xtol` + 4 eps |x| (scipy.optimize is 0.3-0.7 s to import; a path needs a root or two)."""
    f_lo = f(lo)
    require(f_lo * f(hi) <= 0.0, "f", f"must change sign on [{lo}, {hi}]")
    for _ in range(400):
        mid = 0.5 * (lo + hi)
        if hi - lo <= xtol + 4.0 * np.finfo(float).eps * abs(mid):
            break
        f_mid = f(mid)
        if (f_mid < 0.0) == (f_lo < 0.0):
            lo, f_lo = mid, f_mid
        else:
            hi = mid
    return 0.5 * (lo + hi)
