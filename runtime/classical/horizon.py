"""The horizon as the vanishing line of the ground plane: zenith + any number of horizontal VPs.

A Manhattan frame ties the horizon to the focal: with the zenith VP at distance
``d_z`` from the principal point (along the image direction ``n`` of the zenith),
the horizon is the line ``n·p = h`` with ``h = −f²/d_z``. On real photos the focal
is the weak part (two horizontal VPs far apart, or a wrong pair from clutter), and
an error in ``f`` moves the horizon by ``2·Δf/f·h``. But every horizontal direction
of the world — not only two orthogonal ones — has its vanishing point *on* the
horizon (an Atlanta world: one vertical, many horizontal directions). So:

1. **Zenith in the image.** The zenith VP is re-fitted from its own segments alone
   (weighted least squares on the unit homogeneous lines, a 3×3 eigenproblem), so its
   image position does not depend on the focal. Its direction from the principal
   point gives the horizon's orientation (roll); its distance ``d_z`` (may be
   infinite: a level camera) and covariance come with it.
2. **Horizontal VPs.** Among the segments that do not point at the zenith,
   sequential RANSAC finds vanishing points one after another (hypotheses from pairs
   of segments, MSAC score, the best one refined by least squares, its inliers
   removed), each kept while it is significant (the a-contrario test of
   ``vanishing.py``). Each finite one gives an offset ``h_k = n·v_k`` with a variance
   from its covariance.
3. **Consensus.** The offset candidates — the ``h_k`` and the Manhattan ``−f²/d_z`` with
   its focal's uncertainty — vote with a Gaussian kernel of their combined σ; the
   best-supported candidate's compatible votes are averaged by precision. VPs of
   sloped or curved structure (stairs, roofs, arches) vote elsewhere and lose.
4. **Focal.** ``f² = −d_z·h`` when the zenith is finite and on the other side of the
   principal point; it is combined in log f with the Manhattan focal (when the
   segments fixed it) and the prior, each by its precision.

Everything is in the normalised frame of ``vanishing.py`` (origin at the image
centre, y down, unit ``min(W, H)/2`` px).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from runtime.classical.vanishing import ManhattanFit, VPParams, log10_binomial_tail, segment_geometry, sin2_to_points


@dataclass(frozen=True)
class HorizonParams:
    """Tuning of the horizon search (normalised units: half the short image side is 1)."""

    hypotheses: int = 256            # segment pairs drawn for the horizontal VPs
    max_vps: int = 6                 # horizontal VPs searched one after another
    vertical_exclusion: float = 3.0  # segments within this many τ of the zenith VP are not horizontal
    level_deg: float = 0.5           # elevation scatter of real "horizontal" directions (not exactly level)
    min_focal_sigma: float = 0.1     # the Manhattan focal's σ(log f) is at least this (a far VP biases it)
    consensus_sigmas: float = 2.5    # a vote counts for the winning candidate within this many σ
    noise_floor_deg: float = 0.15    # smallest angular noise of a segment assumed in a VP's covariance
    seed: int = 1
    joint: bool = False              # refine zenith, focal and the agreeing horizontal VPs together
    joint_rounds: int = 2            # assignment / refinement rounds of the joint fit
    fit_precision: bool = False      # average the Manhattan estimate at its fitted precision
    segment_sigma_deg: float = 0.5   # angular noise of a segment, to weigh the focal priors against them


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


def _unit(v: np.ndarray) -> np.ndarray:
    return v / max(float(np.linalg.norm(v)), 1e-300)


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


def _offset(v: np.ndarray, cov: np.ndarray, n: np.ndarray) -> tuple[float, float]:
    """``h = n·v_xy/v_z`` of a homogeneous point and its σ (nan/inf at infinity)."""
    if abs(v[2]) < 1e-9 * np.linalg.norm(v):
        return math.nan, math.inf
    h = float(n @ v[:2]) / v[2]
    g = np.array([n[0] / v[2], n[1] / v[2], -h / v[2]])
    return h, math.sqrt(max(float(g @ cov @ g), 0.0))


def horizontal_vps(geo: dict, zenith: np.ndarray | None, tau2: float, vp: VPParams, hp: HorizonParams,
                   seeds: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sequential RANSAC of vanishing points among the segments not pointing at ``zenith``.

    Returns VPs ``[K, 3]``, their covariances ``[K, 3, 3]``, log10 NFA ``[K]`` and a label ``[N]``
    (−1 or the VP index). ``seeds``: extra hypotheses (the Manhattan frame's horizontal VPs).
    """
    n_all = len(geo["length"])
    label = np.full(n_all, -1, np.int64)
    cand = np.ones(n_all, bool)
    if zenith is not None:
        cand &= sin2_to_points(zenith[None], geo)[0] > tau2 * hp.vertical_exclusion ** 2
    idx = np.flatnonzero(cand)
    empty = (np.zeros((0, 3)), np.zeros((0, 3, 3)), np.zeros(0), label)
    if len(idx) < vp.min_inliers:
        return empty
    sub = {k: (v[:, idx] if k == "feats" else v[idx]) for k, v in geo.items()}
    length = sub["length"]
    lines_u = _unit_lines(sub)
    rng = np.random.default_rng(hp.seed)
    pairs = rng.choice(len(idx), size=(hp.hypotheses, 2), p=length / length.sum())
    hyp = np.cross(sub["lines"][pairs[:, 0]], sub["lines"][pairs[:, 1]])
    hyp = np.concatenate([hyp, *(s[None] for s in seeds)]) if seeds else hyp
    norms = np.linalg.norm(hyp, axis=1)
    hyp = hyp[norms > 1e-12] / norms[norms > 1e-12, None]
    gain = np.maximum(0.0, 1.0 - sin2_to_points(hyp, sub) / tau2) * length[None, :]   # [M, n]
    alive = np.ones(len(idx), bool)
    p = 2 * vp.threshold_deg / 180.0
    n_used = len(idx)
    log10_tests = math.log10(max(n_used * (n_used - 1) / 2, 1.0))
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
        inl = alive & (sin2_to_points(v[None], sub)[0] < tau2)
        count = int(inl.sum())
        nfa = log10_tests + float(log10_binomial_tail(n_used, np.array([count]), p)[0])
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
            vps[k], covs[k] = point_from_lines(lines_u[mine], length[mine], noise)
            keep.append(k)
    label[:] = -1
    for new_k, k in enumerate(keep):
        label[idx[own == k]] = new_k
    return vps[keep], covs[keep], nfas[keep], label


def estimate_horizon(fit: ManhattanFit, geo: dict, zen_label: np.ndarray, tau2: float, vp: VPParams,
                     hp: HorizonParams = HorizonParams()) -> Horizon | None:
    """The horizon of a Manhattan fit (``geo``: the fit's segment set, ``zen_label``: its zenith inliers)."""
    noise = math.sin(math.radians(hp.noise_floor_deg))
    up = fit.directions[0]
    f_m = fit.focal_n
    # The zenith as (f·u_x, f·u_y, u_z) with u_y < 0: n = its image direction, 1/d_z = u_z/(f·|u_xy|).
    zen = np.array([f_m * up[0], f_m * up[1], up[2]])
    zen_cov = None
    if zen_label.sum() >= 3:
        z, zen_cov = point_from_lines(_unit_lines(geo)[zen_label], geo["length"][zen_label], noise)
        zen = z if z @ zen >= 0 else -z
    if zen[1] > 0:
        zen = -zen
    zen = _unit(zen)
    n = _unit(zen[:2])
    # Manhattan seeds: the fit's horizontal VPs.
    seeds = [np.array([f_m * d[0], f_m * d[1], d[2]]) for d in fit.directions[1:]]
    vps, covs, nfas, label = horizontal_vps(geo, zen, tau2, vp, hp, seeds)
    offs = np.full(len(vps), math.nan)
    sigs = np.full(len(vps), math.inf)
    # A direction ε above level moves its VP's offset by ε·(f² + |p|²)/f: far VPs say little.
    eps = math.radians(hp.level_deg)
    for k in range(len(vps)):
        offs[k], sigs[k] = _offset(vps[k], covs[k], n)
        if np.isfinite(offs[k]):
            p2 = float(vps[k][:2] @ vps[k][:2]) / vps[k][2] ** 2
            sigs[k] = math.hypot(sigs[k], eps * (f_m * f_m + p2) / f_m)

    # 1/d_z (0 for a level camera, < 0 looking down) and its σ from the zenith's covariance.
    r = float(np.linalg.norm(zen[:2]))
    inv_dz = float(zen[2]) / r
    sig_inv_dz = math.inf
    if zen_cov is not None:
        g = np.array([-zen[2] * zen[0] / r ** 3, -zen[2] * zen[1] / r ** 3, 1 / r])
        sig_inv_dz = math.sqrt(max(float(g @ zen_cov @ g), 0.0))

    # Candidates: each finite VP's offset, and the Manhattan h = −f²/d_z with its focal's uncertainty.
    f_sig_m = max(fit.focal_sigma, hp.min_focal_sigma) if fit.focal_observed else vp.prior_focal_sigma
    h_m = -f_m * f_m * inv_dz
    s_m = math.hypot(2 * abs(h_m) * f_sig_m, f_m * f_m * (sig_inv_dz if math.isfinite(sig_inv_dz) else 0.0))
    cand_h = np.concatenate([offs, [h_m]])
    cand_s = np.concatenate([sigs, [s_m]])
    cand_w = np.concatenate([np.minimum(-nfas, 20.0), [20.0 if fit.significant[0] else 1.0]])
    ok = np.isfinite(cand_h) & np.isfinite(cand_s)
    which = np.flatnonzero(ok)                        # index into the VPs (len(vps): the Manhattan estimate)
    cand_h, cand_s, cand_w = cand_h[ok], cand_s[ok], cand_w[ok]
    s2 = cand_s ** 2
    pair = s2[:, None] + s2[None, :]
    support = (cand_w[None, :] * np.exp(-0.5 * (cand_h[:, None] - cand_h[None, :]) ** 2 / pair)).sum(1)
    c = int(np.argmax(support))
    agree = (cand_h - cand_h[c]) ** 2 <= hp.consensus_sigmas ** 2 * pair[c]
    # The average takes the Manhattan estimate at its own (unfloored) precision: where it agrees, the
    # frame fitted to all segments at once is the better estimate.
    s2_mean = s2.copy()
    if which[-1] == len(vps):
        s_fit = math.hypot(2 * abs(h_m) * fit.focal_sigma if fit.focal_observed else s_m,
                           f_m * f_m * (sig_inv_dz if math.isfinite(sig_inv_dz) else 0.0))
        s2_mean[-1] = max(s_fit, 1e-12) ** 2 if hp.fit_precision else s2[-1]
    prec = cand_w[agree] / s2_mean[agree]
    h = float((prec * cand_h[agree]).sum() / prec.sum())
    h_sig = math.sqrt(1.0 / float((1.0 / s2_mean[agree]).sum()))

    # Focal: zenith and horizon (when finite and on both sides), Manhattan, prior — in log f.
    f_prior = 1 / math.tan(math.radians(vp.prior_fov_deg) / 2)
    priors = [(math.log(f_m), max(fit.focal_sigma, 1e-6))] if fit.focal_observed else \
        [(math.log(f_prior), vp.prior_focal_sigma)]
    terms = list(priors)
    if inv_dz * h < 0 and math.isfinite(sig_inv_dz):
        f2 = -h / inv_dz
        s_log = 0.5 * math.hypot(h_sig / abs(h), sig_inv_dz / abs(inv_dz))
        terms.append((0.5 * math.log(f2), max(s_log, 0.01)))
    wsum = sum(1 / s ** 2 for _, s in terms)
    f = math.exp(sum(m / s ** 2 for m, s in terms) / wsum)
    up_new = _unit(np.array([n[0], n[1], -h / f]))
    f_sig = math.sqrt(1 / wsum)
    chosen = [int(k) for k in which[agree] if k < len(vps)]
    if hp.joint and chosen:
        up_new, f, h, h_sig, f_sig = refine_atlanta(up_new, f, vps[chosen], geo, tau2, priors, hp)
    return Horizon(normal=n, offset=h, offset_sigma=h_sig, focal_n=f, focal_sigma=f_sig, up=up_new,
                   vps=vps, vp_offsets=offs, vp_sigmas=sigs, vp_log10_nfa=nfas, votes=int(agree.sum()), label=label)


def _atlanta_vps(x: np.ndarray, base: np.ndarray) -> np.ndarray:
    """Homogeneous VPs ``[1 + K, 3]`` (zenith first) of parameters ``x = (α, β, log f, φ₁…φ_K)``.

    ``base`` rows: the initial up and two unit vectors orthogonal to it; the up is ``up₀ + α·e₁ + β·e₂``
    normalised, and horizontal direction k is ``cos φ_k·a + sin φ_k·b`` in the plane orthogonal to it.
    """
    up = _unit(base[0] + x[0] * base[1] + x[1] * base[2])
    a = _unit(base[1] - (base[1] @ up) * up)
    b = np.cross(up, a)
    phi = x[3:]
    dirs = np.concatenate([up[None], np.cos(phi)[:, None] * a + np.sin(phi)[:, None] * b])
    f = math.exp(x[2])
    return np.stack([f * dirs[:, 0], f * dirs[:, 1], dirs[:, 2]], axis=1)


def _segment_residuals(vps: np.ndarray, label: np.ndarray, geo: dict) -> tuple[np.ndarray, np.ndarray]:
    """Signed ``sin θ`` ``[K]`` of labelled segments to their VP and ``∂ sin θ/∂vp`` ``[K, 3]``."""
    v = vps[label]
    lines, m, t = geo["lines"], geo["mid"], geo["length"]
    num = (lines * v).sum(1)
    a, b = v[:, 0] - m[:, 0] * v[:, 2], v[:, 1] - m[:, 1] * v[:, 2]
    q = np.maximum(np.hypot(a, b), 1e-12)
    g = np.stack([a, b, -a * m[:, 0] - b * m[:, 1]], axis=1)
    return num / (t * q), (lines - (num / (q * q))[:, None] * g) / (t * q)[:, None]


def refine_atlanta(up: np.ndarray, f: float, hvps: np.ndarray, geo: dict, tau2: float,
                   priors: list[tuple[float, float]], hp: HorizonParams):
    """Zenith, focal and horizontal VPs on one horizon, jointly (Levenberg–Marquardt, length-weighted).

    Every horizontal VP keeps its own azimuth; the up direction and the focal are shared, with
    Gaussian priors ``(mean, σ)`` on log f. Returns (up, f, h, σ_h, σ_log f).
    """
    e1 = _unit(np.cross(up, [0.0, 0.0, 1.0]) if abs(up[2]) < 0.9 else np.cross(up, [1.0, 0.0, 0.0]))
    base = np.stack([up, e1, np.cross(up, e1)])
    a, b = base[1], base[2]
    d = np.stack([hvps[:, 0] / f, hvps[:, 1] / f, hvps[:, 2]], axis=1)
    phi = np.arctan2(d @ b, d @ a)
    x = np.concatenate([[0.0, 0.0, math.log(f)], phi])
    sig_r = math.sin(math.radians(hp.segment_sigma_deg))
    w_sqrt = np.sqrt(geo["length"] / geo["length"].mean())
    prior_m = np.array([m for m, _ in priors])
    prior_s = np.array([s for _, s in priors])
    eps = 1e-6
    P = len(x)

    def jac_vps(x):
        v0 = _atlanta_vps(x, base)
        dv = np.empty(v0.shape + (P,))
        for j in range(P):
            xj = x.copy()
            xj[j] += eps
            dv[..., j] = (_atlanta_vps(xj, base) - v0) / eps
        return v0, dv

    def system(x, label, keep):
        v0, dv = jac_vps(x)
        r, dr = _segment_residuals(v0, label, sub_of(keep))
        ws = w_sqrt[keep] / sig_r
        J = np.einsum("ki,kij->kj", dr, dv[label]) * ws[:, None]
        rp = (x[2] - prior_m) / prior_s
        Jp = np.zeros((len(priors), P))
        Jp[:, 2] = 1 / prior_s
        return np.concatenate([r * ws, rp]), np.concatenate([J, Jp])

    def sub_of(keep):
        return {k: v[keep] for k, v in geo.items() if k != "feats"}

    H = np.eye(P)
    for _ in range(hp.joint_rounds):
        sin2 = sin2_to_points(_atlanta_vps(x, base), geo)
        lab = np.argmin(sin2, axis=0)
        keep = sin2[lab, np.arange(sin2.shape[1])] < tau2
        label = lab[keep]
        if keep.sum() < P + 2:
            break
        r, J = system(x, label, keep)
        cost, mu = float(r @ r), 1e-3
        for _ in range(10):
            H, g = J.T @ J, J.T @ r
            step = np.linalg.solve(H + mu * np.diag(np.diag(H) + 1e-9), -g)
            r_new, J_new = system(x + step, label, keep)
            c_new = float(r_new @ r_new)
            if c_new < cost:
                done = cost - c_new < 1e-8 * cost
                x, r, J, cost, mu = x + step, r_new, J_new, c_new, mu * 0.3
                if done:
                    break
            else:
                mu *= 10
        H = J.T @ J
    v = _atlanta_vps(x, base)
    up_new = _unit(np.array([v[0, 0] / math.exp(x[2]), v[0, 1] / math.exp(x[2]), v[0, 2]]))
    f_new = math.exp(x[2])

    def offset(x):
        u = _unit(base[0] + x[0] * base[1] + x[1] * base[2])
        return -math.exp(x[2]) * u[2] / math.hypot(u[0], u[1])

    h = offset(x)
    grad = np.zeros(P)
    for j in range(3):
        xj = x.copy()
        xj[j] += eps
        grad[j] = (offset(xj) - h) / eps
    cov = np.linalg.inv(H + 1e-9 * np.eye(P))
    return up_new, f_new, h, math.sqrt(max(float(grad @ cov @ grad), 0.0)), math.sqrt(max(cov[2, 2], 0.0))


def fit_horizon(fit: ManhattanFit, segments: np.ndarray, width: int, height: int, vp: VPParams,
                hp: HorizonParams = HorizonParams()) -> Horizon:
    """``estimate_horizon`` on the segments ``fit_manhattan`` used (the ``vp.max_segments`` longest)."""
    geo_all = segment_geometry(np.asarray(segments, np.float64).reshape(-1, 4), width, height)
    order = np.argsort(-geo_all["length"], kind="stable")[:vp.max_segments]
    geo = {k: (v[:, order] if k == "feats" else v[order]) for k, v in geo_all.items()}
    tau2 = math.sin(math.radians(vp.threshold_deg)) ** 2
    return estimate_horizon(fit, geo, fit.label[order] == 0, tau2, vp, hp)
