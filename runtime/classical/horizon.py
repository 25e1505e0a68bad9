"""The horizon as the vanishing line of the ground plane: zenith + any number of horizontal VPs.

A Manhattan frame ties the horizon to the focal: with the zenith VP at distance
``d_z`` from the principal point (along the image direction ``n`` of the zenith),
the horizon is the line ``n·p = h`` with ``h = −f²/d_z``. On real photos the focal
is the weak part (two horizontal VPs far apart, or a wrong pair from clutter), and
an error in ``f`` moves the horizon by ``2·Δf/f·h``. But every horizontal direction
of the world — not only two orthogonal ones — has its vanishing point *on* the
horizon (an Atlanta world: one vertical, many horizontal directions). So:

1. **Zenith.** The zenith VP is re-fitted on its own segments (least squares on the unit
   homogeneous lines), so its distance ``d_z`` from the principal point (infinite for a
   level camera) and its covariance do not depend on the focal. The roll (the horizon's
   orientation, normal ``n``) is the direction of that zenith from the principal point: the
   Manhattan frame's own roll is pulled by its horizontal VPs through the orthogonality and a
   focal that far VPs barely fix, and moves by 0.1–0.2° between near-equal RANSAC optima, which
   a far VP's offset multiplies by its distance.
2. **Horizontal VPs.** Segments within ``vertical_exclusion_deg`` of pointing at the
   zenith are left out (lens distortion and leaning posts make "verticals" miss it).
   Among the rest, sequential RANSAC finds VPs one after another: hypotheses are the
   intersections of every pair of the ``pair_segments`` longest segments (plus the
   Manhattan frame's two), scored by MSAC, the best refined, its inliers removed, kept
   while significant (the a-contrario test of ``vanishing.py``). Then every segment goes
   to the VP it fits best and each VP is refitted on its own segments by Gauss–Newton on
   the angles ``sin θ``, weighted by length² (the algebraic fit is biased when near and far
   segments mix; an angle's variance under endpoint noise goes as 1/length²).
   VP ``k`` votes for the offset ``h_k = n·v_k`` with its measurement σ, and with a
   *vote* σ that adds the level model: a direction ε = ``level_deg`` off level moves
   its VP by ε·(f² + |p|²)/f, so far VPs (nearly parallel lines) say little.
3. **Consensus.** The votes — the ``h_k`` and the Manhattan ``−f²/d_z``, whose focal
   counts with σ ≥ ``min_focal_sigma`` (a wrong horizontal pair fits a wrong focal
   tightly) and whose σ holds the principal point's offset from the image centre
   (``pp_sigma``: the vote is a distance from the assumed principal point, and for a level
   camera it says only "through the centre"; the VPs' own offsets do not depend on it) —
   are scored *horizon first*: each vote's line by how well the segments are
   explained by a few VPs on it (``line_support``; a tight cluster of VPs of one sloped roof
   or ragged façade does not make a line through the others). The best supported wins, and
   the votes within ``consensus_sigmas`` of it are
   averaged by their measurement precision (the Manhattan one at its fitted σ: on a true
   Manhattan scene the joint fit is the better estimate). VPs of sloped or curved
   structure (stairs, roofs, arches) vote elsewhere and lose. The horizon's σ is the
   agreeing votes' scatter (at least their noise; a lone vote keeps its vote σ), and
   ``rival`` the best disagreeing candidate's support over the winner's: both feed the
   calibrator's confidence (``rival`` from the votes' robust likelihood, each a Gaussian of
   its vote σ or an outlier). When the agreeing votes disagree beyond their noise (or one
   vote cannot be checked), the offset is the best supported of ``refine_steps`` lines within
   its 1-σ: VPs fitted one by one carry mixed-in segments of other directions, the line's
   joint support does not (then the same between that line's neighbours, on a finer grid).
4. **Focal.** ``f² = −d_z·h`` when the horizon comes from horizontal VPs and the zenith
   is finite on the other side of the principal point, combined in log f with the
   Manhattan focal (or, when the segments did not fix it, the prior), each by its
   precision — or, when the caller knows the focal (``focal_n``), that one, which also sets the Manhattan
   vote. A focal known only roughly (``focal_n`` with ``focal_sigma``, σ of log f) is a prior instead:
   it joins the Manhattan focal, which then counts at σ ``min_focal_sigma`` (its formal σ, below
   ``focal_sigma_max``, is several times too small on real photos, and a prior could not move it), in the
   vote and in the combination, where the zenith–horizon focal (σ ≥ 1 %) usually outweighs both. The
   camera's up is then ``(n, −h/f)`` normalised.

Everything is in the normalised frame of ``vanishing.py`` (origin at the image
centre, y down, unit ``min(W, H)/2`` px).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from runtime.classical.checks import check_fields
from runtime.classical.vanishing import (ManhattanFit, VPParams, log10_nfa, msac_gain, segment_geometry,
                                        sin2_to_points)


KNOWN_FOCAL_SIGMA = 0.01           # σ(log f) of a focal the caller gives (a lens calibration's, about 1 %)
KNOWN_PP_SIGMA = 0.004             # pp_sigma when the caller gives the principal point (about 1 px at 640×480)


@dataclass(frozen=True)
class HorizonParams:
    """Tuning of the horizon search (normalised units: half the short image side is 1)."""

    pair_segments: int = 64          # the horizontal VPs' hypotheses: all pairs of this many longest segments
    max_vps: int = 6                 # horizontal VPs searched one after another
    vertical_exclusion_deg: float = 7.5   # segments this close to pointing at the zenith are not horizontal
                                          # (lens distortion and leaning posts make "verticals" miss the VP)
    evidence_cap: float = 20.0       # −log10 NFA at which a VP's vote saturates (the zenith estimate votes this)
    level_deg: float = 0.5           # elevation scatter of real "horizontal" directions (not exactly level)
    min_focal_sigma: float = 0.1     # the Manhattan focal's σ(log f) is at least this (a far VP biases it)
    pp_sigma: float = 0.04           # the principal point's offset from the image centre (2 % of the short
                                     # side): the Manhattan vote is measured from the centre and inherits it
    outlier_density: float = 0.25    # ρ of the votes' outlier class: uniform over ~4 normalised units
    consensus_sigmas: float = 2.5    # a vote counts for the winning candidate within this many σ
    noise_floor_deg: float = 0.15    # smallest angular noise of a segment assumed in a VP's covariance
    line_peaks: int = 6              # the winning vote is the horizon best supported by this many VPs on it
                                     # (line_support; 0: by the votes' own robust likelihood)
    refine_steps: int = 21           # then the offset: the best supported of this many lines within its 1-σ
    refine_fine_steps: int = 11      # and of this many between that line's neighbours (a 0.1σ grid alone
                                     # leaves exact data up to 0.05σ off)

    def __post_init__(self) -> None:
        check_fields(self, _HORIZON_RANGES)


_HORIZON_RANGES: dict[str, tuple[type, str]] = {
    "pair_segments": (int, "[2, 4096]"), "max_vps": (int, "[1, 64]"), "vertical_exclusion_deg": (float, "[0, 90)"),
    "evidence_cap": (float, "(0, inf)"), "level_deg": (float, "[0, 90)"), "min_focal_sigma": (float, "[0, inf)"),
    "pp_sigma": (float, "[0, inf)"), "outlier_density": (float, "(0, inf)"), "consensus_sigmas": (float, "(0, inf)"),
    "noise_floor_deg": (float, "[0, 90)"), "line_peaks": (int, "[0, 64]"), "refine_steps": (int, "[1, 1001]"),
    "refine_fine_steps": (int, "[1, 1001]"),
}


@dataclass
class Horizon:
    """The horizon line ``n·p = offset`` and the camera it implies (normalised frame)."""

    normal: np.ndarray               # [2] unit image direction of the zenith from the principal point
    offset: float                    # h: signed distance of the horizon from the principal point along n
    offset_sigma: float              # its 1-σ
    focal_n: float                   # combined focal
    focal_sigma: float               # relative 1-σ of the focal (σ of log f)
    up: np.ndarray                   # [3] camera-frame up, up_y < 0, consistent with (n, h, f)
    vps: np.ndarray                  # [K, 3] unit homogeneous horizontal VPs found (any order)
    vp_offsets: np.ndarray           # [K] their h_k (nan at infinity)
    vp_sigmas: np.ndarray            # [K] their σ_h
    vp_log10_nfa: np.ndarray         # [K]
    votes: int                       # VPs (and the Manhattan estimate) that agree with the offset
    label: np.ndarray                # [N] per segment of the fit's set: −1, or the index of its horizontal VP
    focal_observed: bool = False     # the focal came from the segments (Manhattan or zenith–horizon), not the prior
    rival: float = 0.0               # support of the best disagreeing offset / the winner's (0: unambiguous)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-300)


def _camera_up(n: np.ndarray, h: float, f: float) -> np.ndarray:
    """The camera's up of the horizon ``n·p = h`` under focal ``f``: ``(n, −h/f)`` normalised."""
    return _unit(np.array([n[0], n[1], -h / f]))


def _take(geo: dict, keep: np.ndarray) -> dict:
    return {k: (v[:, keep] if k == "feats" else v[keep]) for k, v in geo.items()}


def _unit_lines(geo: dict) -> np.ndarray:
    lines = geo["lines"]
    return lines / np.linalg.norm(lines, axis=1, keepdims=True)


def point_from_lines(lines_unit: np.ndarray, weight: np.ndarray,
                     noise: float) -> tuple[np.ndarray, np.ndarray]:
    """Weighted least-squares point ``v`` (unit ``[3]``) of unit lines ``[K, 3]`` and its covariance ``[3, 3]``.

    ``v`` minimises Σ w·(l̂·v)² with |v| = 1 (finite or at infinity alike); the covariance lies in the
    tangent plane, from the residual per unit weight (at least ``noise``², the segments' own noise).
    """
    A = (lines_unit * weight[:, None]).T @ lines_unit
    lam, vec = np.linalg.eigh(A)
    v = vec[:, 0]
    k = len(weight)
    w_mean = float(weight.mean())
    sigma2 = max(lam[0] / max(k - 2, 1) / w_mean, noise * noise)
    cov = sigma2 * w_mean * (np.outer(vec[:, 1], vec[:, 1]) / max(lam[1], 1e-300)
                             + np.outer(vec[:, 2], vec[:, 2]) / max(lam[2], 1e-300))
    return v, cov


def _cross3(a: np.ndarray, b) -> np.ndarray:
    """``a × b`` of two 3-vectors (``np.cross``'s products, without its per-call overhead)."""
    a0, a1, a2 = (float(x) for x in a)
    b0, b1, b2 = (float(x) for x in b)
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _segment_residuals(v: np.ndarray, geo: dict) -> tuple[np.ndarray, np.ndarray]:
    """Signed ``sin θ`` ``[K]`` of segments to the VP ``v`` (``[3]``, or ``[K, 3]``: one per segment) and
    ``∂ sin θ/∂vp`` ``[K, 3]`` (the formula of ``vanishing.residuals``)."""
    lines, m, t = geo["lines"], geo["mid"], geo["length"]
    num = (lines * v).sum(1)
    a, b = v[..., 0] - m[:, 0] * v[..., 2], v[..., 1] - m[:, 1] * v[..., 2]
    q = np.maximum(np.hypot(a, b), 1e-12)
    g = np.stack([a, b, -a * m[:, 0] - b * m[:, 1]], axis=1)
    return num / (t * q), (lines - (num / (q * q))[:, None] * g) / (t * q)[:, None]


def point_from_segments(v0: np.ndarray, geo: dict, weight: np.ndarray, noise: float,
                        iterations: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The VP ``[3]`` (unit) minimising Σ w·sin²θ (θ: segment vs the direction from its midpoint to the VP),
    Gauss–Newton from ``v0`` on the sphere, and its covariance ``[3, 3]`` (tangent plane, σ from the
    residuals, at least ``noise``)."""
    v = _unit(v0)
    ws = np.sqrt(weight / weight.mean())
    cov = np.zeros((3, 3))
    for it in range(iterations + 1):
        e1 = _unit(_cross3(v, (1.0, 0.0, 0.0) if abs(v[0]) < 0.9 else (0.0, 1.0, 0.0)))
        e2 = _cross3(v, e1)
        r, dr = _segment_residuals(v, geo)
        J = np.stack([dr @ e1, dr @ e2], axis=1) * ws[:, None]
        rw = r * ws
        H = J.T @ J + 1e-12 * np.eye(2)
        if it == iterations:
            sigma2 = max(float(rw @ rw) / max(len(r) - 2, 1), noise * noise)
            Hi = np.linalg.inv(H)
            B = np.stack([e1, e2], axis=1)
            cov = sigma2 * B @ Hi @ B.T
            break
        step = np.linalg.solve(H, -J.T @ rw)
        v = _unit(v + step[0] * e1 + step[1] * e2)
    return v, cov


def _offset(v: np.ndarray, cov: np.ndarray, n: np.ndarray) -> tuple[float, float]:
    """``h = n·v_xy/v_z`` of a homogeneous point and its σ (nan/inf at infinity)."""
    if abs(v[2]) < 1e-9 * np.linalg.norm(v):
        return math.nan, math.inf
    h = float(n @ v[:2]) / v[2]
    g = np.array([n[0] / v[2], n[1] / v[2], -h / v[2]])
    return h, math.sqrt(max(float(g @ cov @ g), 0.0))


def _not_vertical(geo: dict, zenith: np.ndarray, hp: HorizonParams) -> np.ndarray:
    """``[N]`` bool: the segments not within ``vertical_exclusion_deg`` of pointing at ``zenith``."""
    return sin2_to_points(zenith[None], geo)[0] > math.sin(math.radians(hp.vertical_exclusion_deg)) ** 2


def horizontal_vps(geo: dict, zenith: np.ndarray | None, tau2: float, vp: VPParams, hp: HorizonParams,
                   seeds: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sequential RANSAC of vanishing points among the segments not pointing at ``zenith``.

    Returns VPs ``[K, 3]``, their covariances ``[K, 3, 3]``, log10 NFA ``[K]`` and a label ``[N]``
    (−1 or the VP index). ``seeds``: extra hypotheses (the Manhattan frame's horizontal VPs).
    """
    n_all = len(geo["length"])
    label = np.full(n_all, -1, np.int64)
    cand = np.ones(n_all, bool) if zenith is None else _not_vertical(geo, zenith, hp)
    idx = np.flatnonzero(cand)
    empty = (np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0), label)
    if len(idx) < vp.min_inliers:
        return empty
    sub = {k: (v[:, idx] if k == "feats" else v[idx]) for k, v in geo.items()}
    length = sub["length"]
    lines_u = _unit_lines(sub)
    # Hypotheses: every pair of the longest candidates (deterministic: the set does not depend on draws).
    top = np.argsort(-length, kind="stable")[:hp.pair_segments]
    ii, jj = np.triu_indices(len(top), 1)
    pairs = np.stack([top[ii], top[jj]], axis=1)
    hyp = np.cross(sub["lines"][pairs[:, 0]], sub["lines"][pairs[:, 1]])
    hyp = np.concatenate([hyp, *(s[None] for s in seeds)]) if seeds else hyp
    norms = np.linalg.norm(hyp, axis=1)
    hyp = hyp[norms > 1e-12] / norms[norms > 1e-12, None]
    gain = msac_gain(hyp, sub, tau2)
    alive = np.ones(len(idx), bool)
    n_used = len(idx)
    noise = math.sin(math.radians(hp.noise_floor_deg))
    out_v, out_c, out_nfa = [], [], []
    for k in range(hp.max_vps):
        scores = gain @ alive
        best = int(np.argmax(scores))
        if scores[best] <= 0:
            break
        v = hyp[best]
        for _ in range(2):                            # refine on the inliers, re-assign, refine
            inl = alive & (sin2_to_points(v[None], sub)[0] < tau2)
            if inl.sum() < 2:
                break
            v, cov = point_from_lines(lines_u[inl], length[inl], noise)
        sin2_v = sin2_to_points(v[None], sub)[0]
        inl = alive & (sin2_v < tau2)
        count = int(inl.sum())
        # At τ alone: each point here starts at the crossing of two segments and is refitted to its own
        # inliers, which pulls their residuals below chance's; tested finer too, clutter got through.
        nfa = float(log10_nfa(np.where(inl, 0, -1), sin2_v, 1, n_used, vp.threshold_deg)[0])
        if count < vp.min_inliers or nfa >= math.log10(vp.nfa_max):
            break
        v, cov = point_from_lines(lines_u[inl], length[inl], noise)
        out_v.append(v)
        out_c.append(cov)
        out_nfa.append(nfa)
        label[idx[inl]] = k
        alive &= ~inl
    if not out_v:
        return empty
    # Each segment to the VP it fits best (the sequential search gave early VPs the ambiguous ones),
    # then each VP refitted on its own segments.
    vps, covs, nfas = np.array(out_v), np.array(out_c), np.array(out_nfa)
    sin2 = sin2_to_points(vps, sub)
    own = np.argmin(sin2, axis=0)
    own = np.where(sin2[own, np.arange(len(idx))] < tau2, own, -1)
    keep = []
    for k in range(len(vps)):
        mine = own == k
        if mine.sum() >= vp.min_inliers:
            v0, _ = point_from_lines(lines_u[mine], length[mine], noise)
            # Weights L²: a segment's angle errs by ~σ_px/L under endpoint noise, so L² is its
            # inverse variance (L alone let the many short segments of clutter pull the VP).
            vps[k], covs[k] = point_from_segments(v0, _take(sub, mine), length[mine] ** 2, noise)
            keep.append(k)
    label[:] = -1
    for new_k, k in enumerate(keep):
        label[idx[own == k]] = new_k
    return vps[keep], covs[keep], nfas[keep], label


def _zenith(fit: ManhattanFit, geo: dict, zen_label: np.ndarray, noise: float) -> tuple[np.ndarray, np.ndarray | None]:
    """The zenith VP ``(f·u_x, f·u_y, u_z)`` (unit, pointing up in the image) refitted on its own segments,
    so that its distance from the principal point does not depend on the focal, and its covariance."""
    up, f = fit.directions[0], fit.focal_n
    zen = np.array([f * up[0], f * up[1], up[2]])
    cov = None
    if zen_label.sum() >= 3:
        z, cov = point_from_lines(_unit_lines(geo)[zen_label], geo["length"][zen_label], noise)
        zen = z if z @ zen >= 0 else -z
    if zen[1] > 0:
        zen = -zen
    return _unit(zen), cov


def line_support(offsets: np.ndarray, n: np.ndarray, geo: dict, tau2: float, peaks: int,
                 points: int) -> np.ndarray:
    """How well each candidate horizon ``n·p = h`` (``offsets`` ``[C]``) explains the segments ``geo``
    as lines through a few vanishing points *on it* ``[C]`` (a horizon-first score, in length units).

    The candidate VPs on a line are where the ``points`` longest segments cross it; each scores the
    segments' MSAC gain ``length·max(0, 1 − sin²θ/τ²)``, and the ``peaks`` best are taken one after
    another, each segment counted once (for the first VP that explains it, as in ``horizontal_vps``).
    On the true horizon the segments of each horizontal direction cross it at their common VP; off it
    they scatter.
    """
    offsets = np.asarray(offsets, np.float64)
    length = geo["length"].astype(np.float32)
    if len(length) == 0 or len(offsets) == 0:
        return np.zeros(len(offsets))
    top = np.argsort(-geo["length"], kind="stable")[:points]
    horizons = np.stack([np.full(len(offsets), n[0]), np.full(len(offsets), n[1]), -offsets], axis=1)
    pts = np.cross(geo["lines"][top][None, :, :], horizons[:, None, :]).reshape(-1, 3)
    gain = msac_gain(pts, geo, tau2).reshape(len(offsets), len(top), -1)
    alive = np.ones((len(offsets), len(length)), np.float32)
    rows = np.arange(len(offsets))
    out = np.zeros(len(offsets))
    for _ in range(peaks):
        scores = np.einsum("cbn,cn->cb", gain, alive)
        best = np.argmax(scores, axis=1)
        out += scores[rows, best]
        alive[gain[rows, best] > 0] = 0
    return out


def _best_supported(h: float, deltas: np.ndarray, n: np.ndarray, flat: dict, tau2: float,
                    hp: HorizonParams) -> float | None:
    """The offset among ``h + deltas`` whose line ``line_support`` rates best — among ties (within 0.01 %:
    float32 gains) the one nearest ``h`` — or None when no line has any support."""
    support = line_support(h + deltas, n, flat, tau2, hp.line_peaks, hp.pair_segments)
    if support.max() <= 0:
        return None
    tied = support >= support.max() * (1 - 1e-4)
    return float(h + deltas[np.argmin(np.where(tied, np.abs(deltas), np.inf))])


def _consensus(h: np.ndarray, s_vote: np.ndarray, s_noise: np.ndarray, w: np.ndarray,
               hp: HorizonParams, line: np.ndarray | None = None) -> tuple[float, float, np.ndarray, float]:
    """Robust vote among offsets ``h`` ``[V]``: (offset, σ, the agreeing votes ``[V]`` bool, rival ratio).

    Each vote is a Gaussian of σ ``s_vote`` or an outlier of density ρ; the candidate with the largest
    weighted log-likelihood wins — or, given ``line`` ``[V]`` (``line_support`` of each vote's
    horizon), the one whose horizon the segments support best; the votes within ``consensus_sigmas``
    of it are averaged by their measurement precision ``w/s_noise²`` — or, when they disagree beyond that noise (χ² test at 1 %),
    by ``w/s_vote²``. σ: the agreeing votes' scatter, at least their noise; a lone vote cannot be
    checked and keeps its vote σ.
    """
    s2 = s_vote ** 2
    dens = np.exp(-0.5 * (h[:, None] - h[None, :]) ** 2 / s2[None, :]) / np.sqrt(2 * math.pi * s2)[None, :]
    support = (w[None, :] * np.log1p(dens / hp.outlier_density)).sum(1)
    c = int(np.argmax(support if line is None else line))
    agree = (h - h[c]) ** 2 <= hp.consensus_sigmas ** 2 * (s2 + s2[c])
    rival = float(support[~agree].max() / support[c]) if (~agree).any() and support[c] > 0 else 0.0
    noise2 = np.maximum(s_noise[agree] ** 2, 1e-24)
    prec = w[agree] / noise2
    mean = float((prec * h[agree]).sum() / prec.sum())
    k = int(agree.sum())
    if k >= 2 and not within_noise(h[agree], s_noise[agree], w[agree]):
        # The votes disagree beyond their noise: the scene is not an exact Atlanta/Manhattan world
        # (directions off level, a biased focal), so each counts at its vote σ, model error included.
        noise2 = s2[agree]
        prec = w[agree] / noise2
        mean = float((prec * h[agree]).sum() / prec.sum())
    if k >= 2:
        scatter2 = float((prec * (h[agree] - mean) ** 2).sum() / prec.sum()) / (k - 1)
        sigma = math.sqrt(max(scatter2, 1.0 / float((1.0 / noise2).sum())))
    else:
        sigma = float(s_vote[agree][0])
    return mean, sigma, agree, max(rival, 0.0)


def within_noise(h: np.ndarray, s_noise: np.ndarray, w: np.ndarray) -> bool:
    """Do two or more offsets ``h`` agree within their measurement σ (χ² about their precision-weighted
    mean, test at 1 %)? A lone vote cannot be checked: False."""
    if len(h) < 2:
        return False
    noise2 = np.maximum(s_noise ** 2, 1e-24)
    prec = w / noise2
    mean = float((prec * h).sum() / prec.sum())
    return float(((h - mean) ** 2 / noise2).sum()) <= _chi2_99(len(h) - 1)


def _chi2_99(dof: int) -> float:
    """The 99 % quantile of χ² with ``dof`` degrees of freedom (Wilson–Hilferty)."""
    a = 2.0 / (9.0 * dof)
    return dof * (1.0 - a + 2.3263 * math.sqrt(a)) ** 3


def _focal_terms(fit: ManhattanFit, vp: VPParams, hp: HorizonParams,
                 prior: tuple[float, float] | None) -> list[tuple[float, float]]:
    """``(log f, σ)`` of what the segments and the caller say of the focal before the horizon: the
    Manhattan frame's (or, when the segments did not fix it, the default FoV's) and the caller's prior.
    Beside a prior the frame's σ is at least ``min_focal_sigma``."""
    if fit.focal_observed:
        floor = max(hp.min_focal_sigma, 1e-6) if prior is not None else 1e-6
        terms = [(math.log(fit.focal_n), max(fit.focal_sigma, floor))]
    elif prior is None:
        terms = [(math.log(1 / math.tan(math.radians(vp.prior_fov_deg) / 2)), vp.prior_focal_sigma)]
    else:
        terms = []                                    # the caller's prior replaces the default FoV
    return terms + ([prior] if prior is not None else [])


def _combine(terms: list[tuple[float, float]]) -> tuple[float, float]:
    """The precision-weighted mean of ``(log f, σ)`` terms, as ``(f, σ of log f)``."""
    wsum = sum(1 / s ** 2 for _, s in terms)
    return math.exp(sum(m / s ** 2 for m, s in terms) / wsum), math.sqrt(1 / wsum)


def estimate_horizon(fit: ManhattanFit, geo: dict, zen_label: np.ndarray, tau2: float, vp: VPParams,
                     hp: HorizonParams = HorizonParams(), focal_n: float | None = None,
                     focal_sigma: float | None = None) -> Horizon:
    """The horizon of a Manhattan fit (``geo``: the fit's segment set, ``zen_label``: its zenith inliers).

    ``focal_n``: the camera's known focal (normalised); it then replaces the fitted one in the Manhattan
    vote and the level model, at σ ``KNOWN_FOCAL_SIGMA``, and is the returned focal. With ``focal_sigma``
    (σ of log f) it is a prior on the focal instead, combined with what the segments say."""
    noise = math.sin(math.radians(hp.noise_floor_deg))
    up, f_frame = fit.directions[0], fit.focal_n
    prior = (math.log(float(focal_n)), float(focal_sigma)) if focal_n is not None and focal_sigma is not None else None
    known = focal_n is not None and prior is None
    f_m = float(focal_n) if known else f_frame
    if prior is not None:                             # the Manhattan vote's focal: the frame's and the prior
        f_m, f_prior = _combine(_focal_terms(fit, vp, hp, prior))
    zen, zen_cov = _zenith(fit, geo, zen_label, noise)
    # The roll: the refitted zenith's direction from the principal point (_zenith points it up, y ≤ 0), or
    # the frame's when the zenith lies on the principal point (a camera looking straight up or down).
    if np.hypot(zen[0], zen[1]) >= 1e-9:
        n = _unit(zen[:2])
    else:
        n = _unit(up[:2]) if up[1] < 0 else -_unit(up[:2])
    seeds = [np.array([f_frame * d[0], f_frame * d[1], d[2]]) for d in fit.directions[1:]]   # the frame's VPs
    vps, covs, nfas, label = horizontal_vps(geo, zen, tau2, vp, hp, seeds)

    # Votes of the horizontal VPs: offset, measurement σ, and σ with the level model — a direction ε
    # above level moves its VP's offset by ε·(f² + |p|²)/f, so far VPs say little.
    offs, s_noise, s_vote = (np.full(len(vps), v) for v in (math.nan, math.inf, math.inf))
    eps = math.radians(hp.level_deg)
    for k in range(len(vps)):
        offs[k], s_noise[k] = _offset(vps[k], covs[k], n)
        if np.isfinite(offs[k]):
            p2 = float(vps[k][:2] @ vps[k][:2]) / vps[k][2] ** 2
            s_vote[k] = math.hypot(s_noise[k], eps * (f_m * f_m + p2) / f_m)

    # The Manhattan vote h = −f²/d_z: 1/d_z from the zenith (0 for a level camera, < 0 looking down);
    # it votes with a focal σ of at least min_focal_sigma (a wrong horizontal pair fits a wrong focal
    # tightly) and is averaged at its fitted precision.
    r = max(float(np.linalg.norm(zen[:2])), 1e-12)    # > 0: the zenith is the frame axis nearest the image vertical
    inv_dz = float(zen[2]) / r
    sig_inv_dz = 0.0
    if zen_cov is not None:
        g = np.array([-zen[2] * zen[0] / r ** 3, -zen[2] * zen[1] / r ** 3, 1 / r])
        sig_inv_dz = math.sqrt(max(float(g @ zen_cov @ g), 0.0))
    h_m = -f_m * f_m * inv_dz
    if known:
        f_vote = f_fit = KNOWN_FOCAL_SIGMA
    elif prior is not None:
        # Both at the combination's σ: the frame's formal σ, which the blind path's noise σ uses, is several
        # times too small on real photos, and beside a prior the frame counts at the floored one.
        f_vote = f_fit = f_prior
    else:
        f_vote = max(fit.focal_sigma, hp.min_focal_sigma) if fit.focal_observed else vp.prior_focal_sigma
        f_fit = fit.focal_sigma if fit.focal_observed else vp.prior_focal_sigma
    s_z = f_m * f_m * sig_inv_dz
    h_all = np.concatenate([offs, [h_m]])
    # Both σ of the Manhattan vote carry the principal point's: −f²/d_z is a distance *from* it, and with the
    # zenith at infinity (a level camera) it says "the horizon passes through the image centre" and
    # nothing else — the horizontal VPs lie on the horizon wherever the principal point is.
    sv_all = np.concatenate([s_vote, [math.hypot(2 * abs(h_m) * f_vote, s_z, hp.pp_sigma)]])
    sn_all = np.concatenate([s_noise, [math.hypot(2 * abs(h_m) * f_fit, s_z, hp.pp_sigma)]])
    w_all = np.concatenate([np.minimum(-nfas, hp.evidence_cap), [hp.evidence_cap if fit.significant[0] else 1.0]])
    ok = np.isfinite(h_all) & np.isfinite(sv_all) & np.isfinite(sn_all)
    if not ok.any():                                  # nothing to vote with: the Manhattan camera as it is
        # (with a prior its focal is not the frame's: the up of that horizon under it)
        up_m = up.copy() if prior is None else _camera_up(n, h_m, f_m)
        return Horizon(normal=n, offset=h_m, offset_sigma=math.inf, focal_n=f_m, focal_sigma=f_fit, up=up_m,
                       vps=vps, vp_offsets=offs, vp_sigmas=s_vote, vp_log10_nfa=nfas, votes=0, label=label,
                       rival=1.0, focal_observed=bool(focal_n is not None or fit.focal_observed))
    # Horizon first: the segments' own support of each candidate line picks the winning vote, and then
    # the offset within its 1-σ (the votes' average carries the bias of VPs fitted one by one).
    line, flat = None, _take(geo, _not_vertical(geo, zen, hp))
    if hp.line_peaks > 0:
        line = line_support(h_all[ok], n, flat, tau2, hp.line_peaks, hp.pair_segments)
    h, h_sig, agree, rival = _consensus(h_all[ok], sv_all[ok], sn_all[ok], w_all[ok], hp, line)
    # (Votes that agree within their noise are an exact Atlanta world: their average is the estimate.)
    exact = within_noise(h_all[ok][agree], sn_all[ok][agree], w_all[ok][agree])
    if hp.line_peaks > 0 and hp.refine_steps > 1 and math.isfinite(h_sig) and not exact:
        best = _best_supported(h, np.linspace(-1.0, 1.0, hp.refine_steps) * h_sig, n, flat, tau2, hp)
        if best is not None:
            h = best
            if hp.refine_fine_steps > 1:              # then between the neighbouring lines, finer
                spacing = 2.0 * h_sig / (hp.refine_steps - 1)
                best = _best_supported(h, np.linspace(-1.0, 1.0, hp.refine_fine_steps) * spacing, n, flat, tau2, hp)
                h = h if best is None else best
    from_vps = bool((np.flatnonzero(ok)[agree] < len(vps)).any())

    # Focal, in log f: the Manhattan one (or the prior), and f² = −d_z·h when the horizon comes from
    # horizontal VPs (else it would return the focal itself) and the zenith is finite on the other side.
    if known:                                         # the caller's focal is the camera's: nothing to combine
        return Horizon(normal=n, offset=h, offset_sigma=h_sig, focal_n=f_m, focal_sigma=KNOWN_FOCAL_SIGMA,
                       up=_camera_up(n, h, f_m), vps=vps, vp_offsets=offs, vp_sigmas=s_vote,
                       vp_log10_nfa=nfas, votes=int(agree.sum()), label=label, rival=rival, focal_observed=True)
    terms = _focal_terms(fit, vp, hp, prior)
    zh_focal = from_vps and inv_dz * h < 0 and zen_cov is not None
    if zh_focal:
        s_log = 0.5 * math.hypot(h_sig / abs(h), sig_inv_dz / abs(inv_dz))
        terms.append((0.5 * math.log(-h / inv_dz), max(s_log, 0.01)))
    f, f_sig = _combine(terms)
    return Horizon(normal=n, offset=h, offset_sigma=h_sig, focal_n=f, focal_sigma=f_sig,
                   up=_camera_up(n, h, f), vps=vps, vp_offsets=offs, vp_sigmas=s_vote,
                   vp_log10_nfa=nfas, votes=int(agree.sum()), label=label, rival=rival,
                   focal_observed=bool(fit.focal_observed or zh_focal or prior is not None))


def fit_horizon(fit: ManhattanFit, segments: np.ndarray, width: int, height: int, vp: VPParams,
                hp: HorizonParams = HorizonParams(), focal_n: float | None = None,
                focal_sigma: float | None = None) -> Horizon:
    """``estimate_horizon`` on the segments ``fit_manhattan`` used (the ``vp.max_segments`` longest);
    ``focal_n``: a known focal (normalised), or None to estimate it; ``focal_sigma``: its σ of log f when it
    is only a prior."""
    geo_all = segment_geometry(np.asarray(segments, np.float64).reshape(-1, 4), width, height)
    order = np.argsort(-geo_all["length"], kind="stable")[:vp.max_segments]
    geo = {k: (v[:, order] if k == "feats" else v[order]) for k, v in geo_all.items()}
    tau2 = math.sin(math.radians(vp.threshold_deg)) ** 2
    return estimate_horizon(fit, geo, fit.label[order] == 0, tau2, vp, hp, focal_n, focal_sigma)
