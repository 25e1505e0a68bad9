"""Manhattan vanishing points of line segments, with an unknown focal length.

The scene is assumed to hold three orthogonal line directions (a Manhattan frame:
the world's vertical and two horizontal directions). The camera has square pixels
and its principal point at the image centre; everything here works in the
normalised frame of ``queries.py`` (origin at the centre, y down, unit
``s = min(W, H)/2`` px), where ``K = diag(f_n, f_n, 1)`` and a camera-frame
direction ``d`` has the vanishing point ``v = (f_n·d_x, f_n·d_y, d_z)``.

1. **Lines.** A segment with midpoint ``m`` and direction ``t = p₂ − p₁`` has the
   homogeneous line ``l = m × t = (−t_y, t_x, m_x·t_y − m_y·t_x)``. Its consistency
   with a vanishing point ``v`` is the sine of the angle between ``t`` and the
   direction ``v_xy − m·v_z`` from its midpoint to ``v``:
   ``sin θ = l·v / (|t|·|v_xy − m·v_z|)``, which also holds for ``v`` at infinity.
2. **Hypotheses** (RANSAC, all at once as arrays), drawn with probability ∝ length:
   four segments give two vanishing points ``v₁ = l_i × l_j``, ``v₂ = l_k × l_l``,
   and their orthogonality ``d₁·d₂ = 0`` gives ``f_n² = −(v₁ₓv₂ₓ + v₁ᵧv₂ᵧ)/(v₁_z·v₂_z)``;
   three segments and a focal from a grid give ``v₁`` and ``v₂`` on the polar line
   of ``v₁`` (``d₂ ⟂ d₁``) — they cover the views where ``f`` is not observable (a
   vanishing point at infinity). ``d₃ = d₁ × d₂`` either way.
3. **Score**: Σ over segments of ``length·max(0, 1 − sin²θ/sin²τ)`` with θ the angle
   to the nearest of the three vanishing points (an MSAC score, threshold τ).
4. **Refinement**: Levenberg–Marquardt over the rotation and ``log f`` on the
   inliers' ``sin θ`` (length-weighted), alternating with re-assignment, from the
   ``candidates`` best distinct hypotheses (the best refined score wins). Where the
   marginal σ of ``log f`` (rotation free) shows that the segments do not fix the
   focal (above ``focal_sigma_max``), the focal is held at ``prior_fov_deg``.
5. **Significance** (a contrario): a segment of uniformly random direction agrees
   with a given point within τ with probability ``p = 2τ/π``; a vanishing point with ``k``
   of ``n`` segments is kept when ``NFA = N_tests·P[Binomial(n, p) ≥ k] < nfa_max``,
   ``N_tests = n(n−1)/2`` (the candidate points), tested at τ and at the finer precisions
   ``nfa_precisions·τ`` (each with its own ``p`` and ``k``; the best, times the number of
   precisions). The focal counts as fitted only with two such vanishing points.

A known focal (``fit_manhattan(..., focal_n=)``) makes every hypothesis three segments and that
focal, and is held through the refinement.
"""
from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from runtime.classical.checks import check_fields
from runtime.errors import InvalidOptionError

_TINY = 1e-12
_CHUNK_ELEMENTS = 1 << 18                # float32 elements: 1 MB
# e_k × u = _CROSS_SIGN[k] · u[_CROSS_AXIS[k]]: (0, −u₂, u₁), (u₂, 0, −u₀), (−u₁, u₀, 0)
_CROSS_AXIS = np.array([[0, 2, 1], [2, 0, 0], [1, 0, 0]])
MIN_FIT_SEGMENTS = 4                    # a frame hypothesis takes four segments (two VPs and the focal)
_CROSS_SIGN = np.array([[0.0, -1.0, 1.0], [1.0, 0.0, -1.0], [-1.0, 1.0, 0.0]])
_EYE3 = np.eye(3)
_EYE3.setflags(write=False)


@dataclass(frozen=True)
class VPParams:
    """Tuning of the vanishing-point search (angles in degrees; FoVs across the short image side)."""

    threshold_deg: float = 1.5          # inlier angle τ between a segment and its vanishing point
    hypotheses: int = 1024              # RANSAC hypotheses (half from 4 segments, half from 3 + a focal grid)
    max_segments: int = 400             # the longest segments are used; shorter ones add noise, not support
    fov_range_deg: tuple[float, float] = (15.0, 130.0)   # hypotheses outside it are discarded
    prior_fov_deg: float = 55.0         # focal when the segments do not fix it (a phone's main camera)
    prior_focal_sigma: float = 0.35     # relative spread of real focals around the prior (σ of log f)
    focal_sigma_max: float = 0.08       # relative σ(f) above which the focal counts as unobserved
    noise_floor_deg: float = 0.1        # smallest angular noise assumed per segment (of mean length)
    min_inliers: int = 5                # a vanishing point needs at least this many segments
    nfa_max: float = 0.01               # expected number of chance vanishing points this strong
    # Fractions of τ the frame's significance is also tested at: a few long segments that agree to a
    # fraction of τ (a door's edges and a room's corner) are as unlikely by chance as many that agree to τ.
    nfa_precisions: tuple[float, ...] = (0.25, 0.5, 1.0)
    candidates: int = 3                 # distinct best hypotheses refined; the best refined one wins
    rounds: int = 3                     # assignment / refinement rounds
    seed: int = 0

    def __post_init__(self) -> None:
        check_fields(self, _VP_RANGES)
        lo, hi = _pair(self.fov_range_deg, "fov_range_deg")
        if not 0.0 < lo < hi < 180.0:
            raise InvalidOptionError(f"VPParams.fov_range_deg must be two FoVs 0 < narrow < wide < 180 degrees, "
                                     f"got {self.fov_range_deg!r}.")
        try:
            fracs = tuple(float(x) for x in self.nfa_precisions)
        except (TypeError, ValueError):
            fracs = ()
        if not fracs or not all(0.0 < x <= 1.0 for x in fracs):
            raise InvalidOptionError(f"VPParams.nfa_precisions must be fractions of the threshold in (0, 1], "
                                     f"got {self.nfa_precisions!r}.")
        object.__setattr__(self, "nfa_precisions", fracs)    # fov_range_deg is kept as given: its repr is
                                                              # part of a collection run's recorded identity


MAX_HYPOTHESES = 1 << 16                # 64× the default: each is scored against every segment
_VP_RANGES: dict[str, tuple[type, str]] = {
    "threshold_deg": (float, "(0, 90)"), "hypotheses": (int, f"[2, {MAX_HYPOTHESES}]"),
    "max_segments": (int, f"[{MIN_FIT_SEGMENTS}, 1000000]"), "prior_fov_deg": (float, "(0, 180)"),
    "prior_focal_sigma": (float, "(0, inf)"), "focal_sigma_max": (float, "(0, inf)"),
    "noise_floor_deg": (float, "[0, 90)"), "min_inliers": (int, "[1, 1000000]"), "nfa_max": (float, "(0, inf)"),
    "candidates": (int, "[1, 1024]"), "rounds": (int, "[1, 100]"), "seed": (int, "[0, inf)"),
}


def _pair(value: object, name: str) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise InvalidOptionError(f"VPParams.{name} must be two numbers, got {value!r}.") from None
    return lo, hi


@dataclass
class ManhattanFit:
    """The fitted frame. ``directions`` rows: 0 the zenith (world up, ``up_y < 0``), 1–2 horizontal."""

    directions: np.ndarray              # [3, 3] unit camera-frame directions, rows
    focal_n: float                      # focal / s, s = min(W, H)/2
    focal_observed: bool                # False: the focal is the prior, the segments did not fix it
    label: np.ndarray                   # [N] int8 per input segment: -1 none, 0 zenith VP, 1/2 horizontal VPs
    sin_residual: np.ndarray            # [N] |sin θ| to the assigned VP (1 where unassigned)
    inliers: np.ndarray                 # [3] segments per VP
    log10_nfa: np.ndarray               # [3] log10 NFA per VP (inf below min_inliers)
    significant: np.ndarray             # [3] bool: log10 NFA below log10(nfa_max), support beyond chance
    up_sigma_deg: float                 # 1-σ angular uncertainty of the up direction (with the prior's, if held)
    focal_sigma: float                  # relative 1-σ uncertainty of the focal (inf when unobserved)
    segments_used: int = 0


# --------------------------------------------------------------------------- geometry helpers

def segment_geometry(segments: np.ndarray, width: int, height: int) -> dict[str, np.ndarray]:
    """Normalised-frame geometry of ``[N, 4]`` px segments: lines ``[N, 3]``, midpoints ``[N, 2]``,
    lengths ``[N]`` and the ``[4, N]`` midpoint features of ``sin2_to_points``' denominator."""
    s = min(width, height) / 2
    seg = np.asarray(segments, np.float64).reshape(-1, 4)
    p1 = (seg[:, 0:2] - (width / 2, height / 2)) / s
    p2 = (seg[:, 2:4] - (width / 2, height / 2)) / s
    m, t = (p1 + p2) / 2, p2 - p1
    lines = np.stack([-t[:, 1], t[:, 0], m[:, 0] * t[:, 1] - m[:, 1] * t[:, 0]], axis=1)
    length = np.hypot(t[:, 0], t[:, 1])
    feats = np.stack([np.ones(len(m)), m[:, 0], m[:, 1], (m * m).sum(1)])
    return {"lines": lines, "mid": m, "length": length, "feats": feats}


def sin2_to_points(vps: np.ndarray, geo: dict[str, np.ndarray], fast: bool = False) -> np.ndarray:
    """``sin²θ`` ``[P, N]`` between every segment and every homogeneous point of ``vps`` ``[P, 3]``.

    ``fast``: in float32 (unit points), about twice as fast and ~1e-6 relative — for scoring
    hypotheses, not for the refinement.
    """
    lines, feats, len2 = geo["lines"], geo["feats"], geo["length"] ** 2
    if fast:
        vps = (vps / np.maximum(np.linalg.norm(vps, axis=1, keepdims=True), 1e-300)).astype(np.float32)
        lines, feats, len2 = lines.astype(np.float32), feats.astype(np.float32), len2.astype(np.float32)
    num = vps @ lines.T
    vx, vy, vz = vps[:, 0], vps[:, 1], vps[:, 2]
    # |v_xy − m·v_z|² expanded so that it is one [P, 4] @ [4, N] product, not a [P, N, 2] array
    coef = np.stack([vx * vx + vy * vy, -2 * vz * vx, -2 * vz * vy, vz * vz], axis=1)
    den = coef @ feats
    den *= len2[None, :]
    # In place: these [P, N] arrays are the calibrator's largest (RANSAC scores every hypothesis).
    # A point on the segment's own midpoint has no direction: count it as disagreeing.
    tiny = _TINY if not fast else np.float32(1e-30)
    degenerate = den <= tiny
    np.square(num, out=num)
    np.maximum(den, tiny, out=den)
    num /= den
    np.copyto(num, 1.0, where=degenerate)
    return num


def vps_of(directions: np.ndarray, focal_n: np.ndarray | float) -> np.ndarray:
    """Homogeneous normalised vanishing points ``[..., 3, 3]`` of camera-frame directions ``[..., 3, 3]``."""
    f = np.asarray(focal_n, np.float64)[..., None]
    return np.concatenate([directions[..., :2] * f[..., None], directions[..., 2:3]], axis=-1)


def _focal_range(params: VPParams) -> tuple[float, float]:
    """The least and greatest normalised focal: those of ``fov_range_deg``'s widest and narrowest FoV."""
    narrow, wide = params.fov_range_deg
    return 1 / math.tan(math.radians(wide) / 2), 1 / math.tan(math.radians(narrow) / 2)


def _focal_fixed(f: float, cov: np.ndarray, params: VPParams) -> bool:
    """Do the segments fix a refined focal ``f`` (the marginal σ of log f in ``cov[3, 3]`` at most
    ``focal_sigma_max``), and is it within ``fov_range_deg``?"""
    f_lo, f_hi = _focal_range(params)
    return math.sqrt(max(cov[3, 3], 0.0)) <= params.focal_sigma_max and f_lo <= f <= f_hi


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-300)


def _rotvec(w: np.ndarray) -> np.ndarray:
    """Rotation matrix ``[3, 3]`` of a rotation vector ``[3]`` (Rodrigues)."""
    angle = float(np.linalg.norm(w))
    if angle < 1e-12:
        return np.eye(3)
    k0, k1, k2 = (float(x) / angle for x in w)
    kx = np.array([[0.0, -k2, k1], [k2, 0.0, -k0], [-k1, k0, 0.0]])
    return _EYE3 + math.sin(angle) * kx + (1 - math.cos(angle)) * (kx @ kx)


# --------------------------------------------------------------------------- hypotheses

def _frames_from_two(d1: np.ndarray, d2: np.ndarray) -> np.ndarray:
    """Orthonormal frames ``[M, 3, 3]`` (rows d₁, d₂, d₁×d₂) from nearly orthogonal ``[M, 3]`` pairs."""
    d1 = _unit(d1)
    d2 = _unit(d2 - (d1 * d2).sum(1, keepdims=True) * d1)
    return np.stack([d1, d2, np.cross(d1, d2)], axis=1)


def hypotheses(geo: dict[str, np.ndarray], params: VPParams, rng: np.random.Generator,
               focal_n: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Candidate frames ``[M, 3, 3]`` (rows: directions) and focals ``[M]`` (normalised), all valid;
    with a known ``focal_n`` every hypothesis is three segments and that focal."""
    n = len(geo["length"])
    m_half = params.hypotheses // 2 if focal_n is None else 0         # four-segment hypotheses
    m_three = params.hypotheses // 2 if focal_n is None else params.hypotheses
    prob = geo["length"] / geo["length"].sum()
    idx = rng.choice(n, size=(m_half + m_three, 4), p=prob)
    lines = geo["lines"]
    f_lo, f_hi = _focal_range(params)

    # Four segments: two VPs and the focal from their orthogonality.
    a = idx[:m_half]
    v1 = np.cross(lines[a[:, 0]], lines[a[:, 1]])
    v2 = np.cross(lines[a[:, 2]], lines[a[:, 3]])
    with np.errstate(divide="ignore", invalid="ignore"):
        f2 = -(v1[:, 0] * v2[:, 0] + v1[:, 1] * v2[:, 1]) / (v1[:, 2] * v2[:, 2])
    ok_a = np.isfinite(f2) & (f2 > f_lo * f_lo) & (f2 < f_hi * f_hi)
    fa = np.sqrt(np.where(ok_a, f2, 1.0))
    da1 = np.stack([v1[:, 0], v1[:, 1], fa * v1[:, 2]], axis=1)
    da2 = np.stack([v2[:, 0], v2[:, 1], fa * v2[:, 2]], axis=1)

    # Three segments and a focal from a grid around the prior: the second VP on the first's polar line.
    b = idx[m_half:]
    grid = np.array([params.prior_fov_deg * k for k in (0.7, 0.85, 1.0, 1.2, 1.45)])
    fb = 1 / np.tan(np.radians(np.resize(grid, m_three)) / 2) if focal_n is None else np.full(m_three, float(focal_n))
    w1 = np.cross(lines[b[:, 0]], lines[b[:, 1]])
    db1 = _unit(np.stack([w1[:, 0], w1[:, 1], fb * w1[:, 2]], axis=1))
    polar = np.stack([db1[:, 0] / fb, db1[:, 1] / fb, db1[:, 2]], axis=1)
    w2 = np.cross(polar, lines[b[:, 2]])
    db2 = np.stack([w2[:, 0] / fb, w2[:, 1] / fb, w2[:, 2]], axis=1)

    frames = _frames_from_two(np.concatenate([da1, db1]), np.concatenate([da2, db2]))
    focal = np.concatenate([fa, fb])
    # A segment drawn twice gives v = l × l = 0: its "frame" is not a rotation.
    ok = np.concatenate([ok_a, np.ones(m_three, bool)]) & (np.abs(np.linalg.det(frames)) > 0.5)
    return frames[ok], focal[ok]


def _chunk_rows(n_cols: int, per_row: int = 1) -> int:
    """Rows of ``per_row`` points each per chunk, so that a chunk's ``[rows·per_row, n_cols]`` float32
    temporaries stay near the size of a core's L2 cache: one pass over arrays of several MB ran at
    0.6× the speed in chunks (RANSAC's 1024 hypotheses × 3 VPs × 400 segments: 4.7 against 2.9 ms)."""
    return max(1, _CHUNK_ELEMENTS // max(1, n_cols * per_row))


def _msac(sin2: np.ndarray, tau2: float) -> np.ndarray:
    """``max(0, 1 − sin²/τ²)`` of float32 ``sin2``, computed in place (and returned)."""
    sin2 *= np.float32(-1.0 / tau2)
    sin2 += 1
    np.maximum(sin2, 0, out=sin2)
    return sin2


def msac_gain(points: np.ndarray, geo: dict[str, np.ndarray], tau2: float) -> np.ndarray:
    """``[P, N]`` float32 MSAC gains ``length·max(0, 1 − sin²θ/τ²)`` of every segment for every point
    ``[P, 3]`` (float32 ``sin2_to_points``)."""
    n = len(geo["length"])
    length = geo["length"].astype(np.float32)
    out = np.empty((len(points), n), np.float32)
    step = _chunk_rows(n)
    for i in range(0, len(points), step):
        np.multiply(_msac(sin2_to_points(points[i:i + step], geo, fast=True), tau2), length, out=out[i:i + step])
    return out


def score_frames(frames: np.ndarray, focal: np.ndarray, geo: dict[str, np.ndarray], tau2: float) -> np.ndarray:
    """MSAC score ``[M]`` of each frame: Σ length·max(0, 1 − sin²θ/τ²), θ to the nearest of its three VPs."""
    m, n = len(frames), len(geo["length"])
    vps = vps_of(frames, focal).reshape(3 * m, 3)
    length = geo["length"].astype(np.float32)
    out = np.empty(m)
    step = _chunk_rows(n, 3)
    for i in range(0, m, step):
        sin2 = sin2_to_points(vps[3 * i:3 * (i + step)], geo, fast=True).reshape(-1, 3, n).min(axis=1)
        out[i:i + step] = _msac(sin2, tau2) @ length
    return out


# --------------------------------------------------------------------------- refinement

def _cross_pick(label: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What ``residuals`` needs of a labelling ``[K]`` to form ``e_k × u`` row by row (the labels stay
    fixed through a refinement, so this is made once for all its steps)."""
    return np.arange(len(label))[:, None], _CROSS_AXIS[label], _CROSS_SIGN[label]


def residuals(base: np.ndarray, focal_n: float, label: np.ndarray, geo: dict, w_sqrt: np.ndarray,
              with_focal: bool = True, pick: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Signed, weighted ``sin θ`` ``[K]`` of each labelled segment to its VP, and the Jacobian ``[K, 3|4]``.

    ``base`` ``[3, 3]`` has the directions as columns; the parameters are a rotation
    ``ω`` applied on the right (``d_k = base·R(ω)·e_k``, so ``∂d_k/∂ω = −base·[e_k]×``)
    and ``log f`` (the last column, when ``with_focal``), all at zero. ``pick``: ``_cross_pick(label)``.
    """
    f = focal_n
    scale = np.array([f, f, 1.0])
    vp = base.T[label] * scale                        # [K, 3] each segment's own VP
    lines, m, t = geo["lines"], geo["mid"], geo["length"]
    num = (lines * vp).sum(1)
    a, b = vp[:, 0] - m[:, 0] * vp[:, 2], vp[:, 1] - m[:, 1] * vp[:, 2]
    q = np.maximum(np.hypot(a, b), _TINY)
    r = num / (t * q)
    # ∂r/∂vp = (l − (num/q²)·g) / (|t|·q), g = ∂(q²/2)/∂vp = (a, b, −a·m_x − b·m_y)
    g = np.stack([a, b, -a * m[:, 0] - b * m[:, 1]], axis=1)
    dr_dvp = (lines - (num / (q * q))[:, None] * g) / (t * q)[:, None]
    u = (dr_dvp * scale) @ base                       # the gradient in the frame's own axes
    rows, axis, sign = pick if pick is not None else _cross_pick(label)
    cols = [sign * u[rows, axis]]                     # e_k × u
    if with_focal:
        cols.append((dr_dvp[:, :2] * vp[:, :2]).sum(1, keepdims=True))
    return w_sqrt * r, w_sqrt[:, None] * np.concatenate(cols, axis=1)


def refine(frame: np.ndarray, focal_n: float, label: np.ndarray, geo: dict, weight: np.ndarray,
           fixed_focal: float | None = None, iterations: int = 15,
           noise_floor: float = 0.0) -> tuple[np.ndarray, float, np.ndarray, float]:
    """Levenberg–Marquardt over rotation (and ``log f`` unless ``fixed_focal``) on the labelled segments.

    ``frame`` ``[3, 3]`` rows are directions; ``label`` ``[K]`` the VP of each of the ``K``
    segments in ``geo``. Returns the frame, the focal, the parameter covariance ``[P, P]``
    and the weighted RMS residual (in sin θ). The covariance takes σ from the residuals,
    but at least ``noise_floor``: exact data would otherwise make an unobservable
    parameter look certain.
    """
    base = frame.T.copy()                             # columns: directions
    f = float(fixed_focal if fixed_focal is not None else focal_n)
    with_focal = fixed_focal is None
    w_sqrt = np.sqrt(weight)
    pick = _cross_pick(label)
    r, J = residuals(base, f, label, geo, w_sqrt, with_focal, pick)
    cost, mu = float(r @ r), 1e-3
    for _ in range(iterations):
        H, g = J.T @ J, J.T @ r
        damped = H.copy()
        damped.flat[::len(H) + 1] += mu * (H.diagonal() + 1e-12)
        step = np.linalg.solve(damped, -g)
        base_new = base @ _rotvec(step[:3])
        f_new = f * math.exp(step[3]) if with_focal else f
        r_new, J_new = residuals(base_new, f_new, label, geo, w_sqrt, with_focal, pick)
        c_new = float(r_new @ r_new)
        if c_new < cost:
            done = cost - c_new < 1e-10 * max(cost, 1e-30)
            base, f, r, J, cost, mu = base_new, f_new, r_new, J_new, c_new, mu * 0.3
            if done:
                break
        else:
            mu *= 10
    dof = max(len(r) - J.shape[1], 1)
    w_mean = max(float(weight.mean()), 1e-30)
    sigma2 = cost / dof / w_mean                      # per segment of mean weight
    H = J.T @ J / w_mean
    # inv, not pinv: a direction the segments do not constrain must come out uncertain, not exact.
    cov = np.linalg.inv(H + 1e-12 * max(np.trace(H), 1e-30) * np.eye(len(H))) * max(sigma2, noise_floor ** 2)
    return base.T.copy(), f, cov, math.sqrt(sigma2)


# --------------------------------------------------------------------------- significance

@functools.lru_cache(maxsize=64)
def _log_binomial_coefficients(n: int) -> np.ndarray:
    """``log C(n, j)`` for j = 0…n (read-only; one fit asks for the same few n many times)."""
    logfact = np.concatenate([[0.0], np.cumsum(np.log(np.arange(1, n + 1)))])
    out = logfact[n] - logfact - logfact[::-1]
    out.setflags(write=False)
    return out


@functools.lru_cache(maxsize=64)
def _log_tail_table(n: int, ps: tuple[float, ...]) -> np.ndarray:
    """``ln P[Binomial(n, p) ≥ k]`` ``[P, n + 1]`` for k = 0…n, each p of ``ps`` (read-only: one fit tests the
    same n and precisions for every labelling, so only the counts change)."""
    p = np.asarray(ps, np.float64)
    j = np.arange(n + 1)
    logpmf = (_log_binomial_coefficients(n)[None] + j[None] * np.log(p)[:, None]
              + (n - j)[None] * np.log1p(-p)[:, None])                        # [P, n + 1]
    # tail[k] = log Σ_{j ≥ k} pmf(j), a reversed log-cumulative-sum
    top = np.maximum.accumulate(logpmf[:, ::-1], axis=1)[:, ::-1]
    peak = logpmf.max(axis=1, keepdims=True)
    with np.errstate(divide="ignore"):
        tail = np.log(np.cumsum(np.exp(logpmf - peak)[:, ::-1], axis=1)[:, ::-1]) + peak
    tail = np.maximum(tail, top)                      # guard the far tail against underflow to -inf
    tail.setflags(write=False)
    return tail


def log10_binomial_tail(n: int, k: np.ndarray, p: float | np.ndarray) -> np.ndarray:
    """``log10 P[Binomial(n, p) ≥ k]`` for each ``k`` ``[V]``; for probabilities ``p`` ``[P]`` (in (0, 1)),
    ``[P, V]`` with ``k`` ``[V]`` or ``[P, V]``. ``k > n`` is clipped to ``n`` (conservative: ``P[X = n]``,
    not −∞)."""
    k = np.asarray(k, np.int64)
    ps = np.atleast_1d(np.asarray(p, np.float64))
    tail = _log_tail_table(int(n), tuple(float(x) for x in ps))
    kk = np.broadcast_to(k, (len(ps), k.shape[-1]))
    out = np.where(kk <= 0, 0.0, np.take_along_axis(tail, np.clip(kk, 0, n), axis=1) / math.log(10))
    return out[0] if np.ndim(p) == 0 else out


# --------------------------------------------------------------------------- the search

def _assign(frame: np.ndarray, focal_n: float, geo: dict, tau2: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest VP ``[N]`` int8 (-1 beyond τ) and its sin² ``[N]``."""
    sin2 = sin2_to_points(vps_of(frame[None], focal_n)[0], geo)
    label = np.argmin(sin2, axis=0)
    best = sin2[label, np.arange(sin2.shape[1])]
    return np.where(best < tau2, label, -1).astype(np.int8), best


def _subset(geo: dict, keep: np.ndarray) -> dict:
    return {k: (v[:, keep] if k == "feats" else v[keep]) for k, v in geo.items()}


def _orient(frame: np.ndarray) -> np.ndarray:
    """Rows reordered so row 0 is the direction nearest the image vertical, signed up (y < 0)."""
    zen = int(np.argmax(np.abs(frame[:, 1])))
    order = [zen] + [k for k in range(3) if k != zen]
    out = frame[order].copy()
    if out[0, 1] > 0:
        out[0] = -out[0]
    if np.linalg.det(out) < 0:
        out[2] = -out[2]
    return out


def _noise_floor(params: VPParams) -> float:
    return math.sin(math.radians(params.noise_floor_deg))


def log10_nfa(label: np.ndarray, sin2: np.ndarray, k_vps: int, n_used: int, threshold_deg: float,
              precisions: tuple[float, ...] = (1.0,)) -> np.ndarray:
    """log10 NFA ``[k_vps]`` of the points that ``label`` ``[M]`` (−1: none) assigns segments to, given their
    ``sin²θ`` ``[M]`` to it, among ``n_used`` segments: the least over ``τ_j = precisions·threshold_deg`` of
    ``N_tests·P[Binomial(n, 2τ_j/π) ≥ k_j]``, with ``k_j`` the segments within ``τ_j`` and ``N_tests`` the
    candidate points times the precisions tried.
    """
    taus = threshold_deg * np.asarray(precisions, np.float64)
    base = math.log10(max(n_used * (n_used - 1) / 2, 1.0) * len(taus))
    within = np.sin(np.radians(taus)) ** 2
    counts = np.stack([np.bincount(label[(label >= 0) & (sin2 < t2)], minlength=k_vps)[:k_vps] for t2 in within])
    return base + log10_binomial_tail(n_used, counts, 2 * taus / 180.0).min(axis=0)


def _significance(label: np.ndarray, sin2: np.ndarray, n_used: int, params: VPParams) -> tuple[np.ndarray, np.ndarray]:
    """Inlier counts ``[3]`` and log10 NFA ``[3]`` (inf below ``min_inliers``) of a labelling ``[n_used]``."""
    counts = np.bincount(label[label >= 0], minlength=3)[:3]
    nfa = log10_nfa(label, sin2, 3, n_used, params.threshold_deg, params.nfa_precisions)
    return counts, np.where(counts >= params.min_inliers, nfa, np.inf)


def _distinct(frames: np.ndarray, order: np.ndarray, k: int, min_angle_deg: float = 3.0) -> list[int]:
    """Up to ``k`` indices from ``order`` whose frames differ (up to axis order and sign) by > ``min_angle``."""
    tol = 3.0 - 3.0 * math.cos(math.radians(min_angle_deg))
    chosen: list[int] = []
    for i in order[: 20 * k]:                          # the best few dozen hypotheses, not the segments
        same = [3.0 - np.abs(frames[i] @ frames[j].T).max(axis=1).sum() < tol for j in chosen]
        if not any(same):
            chosen.append(int(i))
            if len(chosen) == k:
                break
    return chosen


def _free_focal_trial(frame: np.ndarray, f: float, label: np.ndarray, inl: np.ndarray, geo: dict, tau2: float,
                      params: VPParams) -> tuple[np.ndarray, float] | None:
    """The frame and focal refined with the focal free, if that makes two vanishing points significant
    and the focal well fixed and in range; else None."""
    sub = _subset(geo, inl)
    frame_t, f_t, cov, _ = refine(frame, f, label[inl].astype(np.int64), sub, sub["length"],
                                  noise_floor=_noise_floor(params))
    if not _focal_fixed(f_t, cov, params):
        return None
    label_t, sin2_t = _assign(frame_t, f_t, geo, tau2)
    _, nfa = _significance(label_t, sin2_t, len(label_t), params)
    return (frame_t, f_t) if (nfa < math.log10(params.nfa_max)).sum() >= 2 else None


def _refine_candidate(frame: np.ndarray, f: float, geo: dict, tau2: float,
                      params: VPParams, known: bool = False) -> tuple[np.ndarray, float, bool]:
    """Alternate assignment and LM from one hypothesis; returns frame, focal, whether the focal was fitted
    (``known``: ``f`` is the camera's, held throughout)."""
    f_prior = 1 / math.tan(math.radians(params.prior_fov_deg) / 2)
    log10_max = math.log10(params.nfa_max)
    fixed: float | None = f if known else None
    for _ in range(params.rounds):
        label, sin2 = _assign(frame, f, geo, tau2)
        # A lone segment is no evidence of a VP, yet it can pull an ill-conditioned focal
        # (two far VPs) by 30 %: VPs of one segment do not steer the fit.
        counts, nfa = _significance(label, sin2, len(label), params)
        sig = nfa < log10_max
        inl = (label >= 0) & (counts >= 2)[np.maximum(label, 0)]
        if inl.sum() < 3:
            break
        if fixed is None and sig.sum() < 2:
            # The focal needs two real vanishing points. With one, the hypothesis's focal (from three or four
            # segments) can hold the second's segments just off it, so it is tried free before it is held.
            trial = _free_focal_trial(frame, f, label, inl, geo, tau2, params) if sig.sum() == 1 else None
            if trial is not None:
                frame, f = trial
                continue
            fixed = f = f_prior
        sub = _subset(geo, inl)
        frame, f, cov, _ = refine(frame, f, label[inl].astype(np.int64), sub, sub["length"], fixed_focal=fixed,
                                  noise_floor=_noise_floor(params))
        if fixed is None and not _focal_fixed(f, cov, params):
            fixed = f = f_prior                       # the segments do not fix f: hold it at the prior
    return frame, f, fixed is None


def fit_manhattan(segments: np.ndarray, width: int, height: int, params: VPParams = VPParams(),
                  focal_n: float | None = None) -> ManhattanFit | None:
    """The Manhattan frame and focal of ``[N, 4]`` px segments, or None with fewer than 4 segments;
    ``focal_n``: the camera's known focal (normalised), held (and reported as observed, σ 0)."""
    seg = np.asarray(segments, np.float64).reshape(-1, 4)
    n_all = len(seg)
    if n_all < MIN_FIT_SEGMENTS:
        return None
    geo_all = segment_geometry(seg, width, height)
    order = np.argsort(-geo_all["length"], kind="stable")[:params.max_segments]
    geo = _subset(geo_all, order)
    tau2 = math.sin(math.radians(params.threshold_deg)) ** 2
    rng = np.random.default_rng(params.seed)

    frames, focal = hypotheses(geo, params, rng, focal_n)
    if len(frames) == 0:
        return None
    scores = score_frames(frames, focal, geo, tau2)
    best = None
    for i in _distinct(frames, np.argsort(-scores, kind="stable"), params.candidates):
        frame, f, observed = _refine_candidate(frames[i], float(focal[i]), geo, tau2, params, focal_n is not None)
        score = float(score_frames(frame[None], np.array([f]), geo, tau2)[0])
        if best is None or score > best[0]:
            best = (score, frame, f, observed)
    _, frame, f, observed = best
    frame = _orient(frame)

    # Labels, significance and uncertainty for every input segment, in input order.
    label_used, sin2_used = _assign(frame, f, geo, tau2)
    label = np.full(n_all, -1, np.int8)
    sin_res = np.ones(n_all)
    label[order] = label_used
    sin_res[order] = np.sqrt(np.minimum(sin2_used, 1.0))
    counts, nfa = _significance(label_used, sin2_used, len(order), params)
    significant = nfa < math.log10(params.nfa_max)
    # (A known focal was held, so observed is False here and the uncertainty holds it too.)
    up_sigma, f_sigma = _uncertainty(frame, f, label_used, significant, geo, None if observed else f,
                                     _noise_floor(params))
    if focal_n is not None:
        observed, f_sigma = True, 0.0
    elif not observed:
        # A held focal moves a finite zenith VP's up direction: θ (to the optical axis) changes by
        # −sin θ·cos θ per unit of log f.
        up_z = abs(float(frame[0, 2]))
        tilt = up_z * math.sqrt(max(0.0, 1 - up_z * up_z)) * params.prior_focal_sigma
        up_sigma = math.hypot(up_sigma, math.degrees(tilt))
    return ManhattanFit(directions=frame, focal_n=float(f), focal_observed=observed, label=label,
                        sin_residual=sin_res, inliers=counts, log10_nfa=nfa,
                        significant=significant, up_sigma_deg=up_sigma,
                        focal_sigma=f_sigma, segments_used=len(order))


def _uncertainty(frame: np.ndarray, f: float, label: np.ndarray, significant: np.ndarray, geo: dict,
                 fixed: float | None, noise_floor: float) -> tuple[float, float]:
    """1-σ of the up direction (degrees) and relative σ of the focal, from the final inliers."""
    inl = (label >= 0) & significant[np.maximum(label, 0)]
    if inl.sum() < 4:
        return math.inf, math.inf
    sub = _subset(geo, inl)
    lab = label[inl].astype(np.int64)
    _, _, cov, _ = refine(frame, f, lab, sub, sub["length"], fixed_focal=fixed, iterations=0, noise_floor=noise_floor)
    # The up direction is row 0 = base·R(ω)·e₀; its tangent moves are ω × e₀ in the frame's own axes.
    rot = cov[:3, :3]
    var_up = rot[1, 1] + rot[2, 2]                    # rotations about the other two axes tilt it
    up_sigma = math.degrees(math.sqrt(max(var_up, 0.0)))
    f_sigma = math.sqrt(max(cov[3, 3], 0.0)) if fixed is None else math.inf
    return up_sigma, f_sigma
