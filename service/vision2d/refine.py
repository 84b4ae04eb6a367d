"""Sub-pixel corners: refine a verified homography geometrically (LM) and photometrically (ECC).

Two steps, each kept only when it lowers its own residual and moves no corner farther than a
bound (a wrong convergence is refused, the previous homography kept):

- :func:`refine_geometric`: Levenberg–Marquardt over the 8 parameters of H (H[2, 2] = 1, in
  Hartley-normalised coordinates) on all the inliers, minimising the symmetric transfer error
  (frame-side and reference-side distances, pixels) with a Huber loss. RANSAC/MAGSAC only
  fit the forward error of a sample or a weighted subset; OpenCV has no symmetric-transfer LM.
- :func:`refine_photometric`: ECC direct alignment (``cv2.findTransformECC``, MOTION_HOMOGRAPHY)
  of the reference image (the training view's pixels inside its corners) to the frame, coarse to
  fine on an image pyramid, with bounded iterations and a time budget. Its residual is the ECC
  correlation of the reference with the frame warped back by H, measured before and after.

The detector runs the geometric step on every detection it reports (``RefineConfig``); the
photometric step needs the reference image, which a stored model does not keep, so callers
that hold it (the corner benchmark, a model built in memory) call :func:`refine_photometric`.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np

if TYPE_CHECKING:
    from .detector import Detection2D

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class RefineConfig:
    """What refines a verified homography, and the bounds that make a refinement acceptable.

    Attributes:
        geometric: run the Levenberg–Marquardt step on the inliers.
        lm_iters: most LM iterations.
        huber_px: Huber loss scale of the transfer residuals, pixels (for an inlier of average
            keypoint size: each residual is divided by its keypoint's relative size).
        photometric: run the photometric step (only where a reference image is given).
        photometric_method: ``"direct"`` (robust direct alignment, :mod:`.align`) or
            ``"ecc"`` (``cv2.findTransformECC``).
        photometric_budget_ms: wall-clock budget of the photometric step; levels left when it
            is spent are skipped (what was reached is what is judged).
        min_correlation: a photometric result whose correlation with the reference is below
            this is refused (the reference is not what is in the frame: wrong texture).
        max_corner_shift: largest corner move a step may make, as a fraction of the quad's
            diagonal (0.02 = 2 %); a step that moves any corner farther is refused.
        lk_points: most frame pixels the direct alignment uses (strongest gradients).
        lk_min_points: fewer textured pixels than this: the step is refused (a flat image).
        lk_min_gradient: a pixel's Sobel gradient must exceed this, grey levels per pixel.
        lk_huber: Huber scale of the photometric residuals, in robust standard deviations.
        lk_blur_px: coarse to fine: the Gaussian σ (frame pixels) of each level, 0 = unblurred.
        lk_iters: most Gauss–Newton iterations per level.
        ecc_levels: ECC pyramid levels above the working level (coarse to fine).
        ecc_iters: most ECC iterations per level.
        ecc_eps: ECC stops when the correlation gains less than this in one iteration.
        ecc_blur: size of the Gaussian both images are smoothed with inside ECC, pixels (odd).
    """

    geometric: bool = True
    lm_iters: int = 15
    huber_px: float = 0.5
    photometric: bool = True
    photometric_method: Literal["direct", "ecc"] = "direct"
    photometric_budget_ms: float = 20.0
    min_correlation: float = 0.6
    max_corner_shift: float = 0.02
    lk_points: int = 1500
    lk_min_points: int = 200
    lk_min_gradient: float = 8.0
    lk_huber: float = 1.5
    lk_blur_px: tuple[float, ...] = (0.0,)
    lk_iters: int = 4
    ecc_levels: int = 0
    ecc_iters: int = 10
    ecc_eps: float = 1e-4
    ecc_blur: int = 1


#: The detector's default: the geometric step on (the photometric one needs a reference image).
DEFAULT_REFINE = RefineConfig()


@dataclass(frozen=True)
class StepResult:
    """The outcome of one refinement step.

    Attributes:
        homography: (3, 3) float64, the refined homography when ``accepted``, else the input.
        accepted: the step lowered its residual within the corner bound.
        before: the residual before (LM: RMS symmetric transfer error, px; ECC: correlation).
        after: the residual of the candidate (NaN when the step failed).
        shift_px: largest corner move of the candidate, pixels (NaN when it failed).
        reason: why it was refused (``""`` when accepted).
    """

    homography: np.ndarray
    accepted: bool
    before: float
    after: float
    shift_px: float
    reason: str = ""


def project(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    p = xy @ H[:, :2].T + H[:, 2]
    w = p[:, 2:3]
    w = np.where(np.abs(w) < 1e-12, 1e-12, w)
    return np.asarray(p[:, :2] / w)


def _normaliser(xy: np.ndarray) -> np.ndarray:
    """Hartley similarity: centroid to the origin, mean distance √2."""
    c = xy.mean(axis=0)
    d = float(np.mean(np.linalg.norm(xy - c, axis=1)))
    s = math.sqrt(2.0) / max(d, 1e-9)
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def corner_shift(H0: np.ndarray, H1: np.ndarray, ref_corners: np.ndarray) -> tuple[float, float]:
    """(largest corner move px, the quad's diagonal px) between two homographies."""
    q0 = project(H0, ref_corners)
    q1 = project(H1, ref_corners)
    diag = max(float(np.linalg.norm(q0[2] - q0[0])), float(np.linalg.norm(q0[3] - q0[1])), 1e-9)
    move = np.linalg.norm(q1 - q0, axis=1)
    return (float(move.max()) if np.all(np.isfinite(move)) else math.inf), diag


def _sym_residuals(
    hs: np.ndarray, src_n: np.ndarray, dst_n: np.ndarray, ks: np.ndarray, kd: np.ndarray
) -> np.ndarray | None:
    """Forward (frame side) and backward (reference side) residuals, (m, 4n), for m parameter
    vectors (m, 8) at once (the LM Jacobian's finite differences in one batch).

    ``kd``/``ks`` (n,) turn normalised units into pixels divided by each point's relative
    position uncertainty. None when a homography is singular.
    """
    m = hs.shape[0]
    Hs = np.concatenate([hs, np.ones((m, 1))], axis=1).reshape(m, 3, 3)
    det = np.linalg.det(Hs)
    if not np.all(np.abs(det) > 1e-15):
        return None
    His = np.linalg.inv(Hs)

    def proj(Hb: np.ndarray, xy: np.ndarray) -> np.ndarray:
        q = Hb[:, :, :2] @ xy.T + Hb[:, :, 2:3]  # (m, 3, n)
        w = q[:, 2:3, :]
        return np.asarray(q[:, :2, :] / np.where(np.abs(w) < 1e-12, 1e-12, w))

    fwd = (proj(Hs, src_n) - dst_n.T) / kd
    bwd = (proj(His, dst_n) - src_n.T) / ks
    return np.concatenate([fwd.reshape(m, -1), bwd.reshape(m, -1)], axis=1)


def _huber_cost(r: np.ndarray, delta: float) -> tuple[float, np.ndarray]:
    """(Σ Huber ρ of the point distances, per-residual IRLS weights (len(r),)).

    ``r`` is laid out as :func:`_sym_residuals` writes it: forward u, forward v, backward u,
    backward v, n each.
    """
    rr = r.reshape(2, 2, -1)
    d = np.hypot(rr[:, 0], rr[:, 1])
    rho = np.where(d <= delta, d * d, 2.0 * delta * d - delta * delta)
    w = np.where(d <= delta, 1.0, delta / np.maximum(d, 1e-12))
    return float(rho.sum()), np.repeat(w[:, None, :], 2, axis=1).ravel()


def _lm(
    h: np.ndarray, resid: Callable[[np.ndarray], np.ndarray | None], cfg: RefineConfig
) -> tuple[np.ndarray, float]:
    """Levenberg–Marquardt with IRLS Huber weights from ``h`` (8,): (the solution, its cost).

    ``resid`` maps (m, 8) parameter vectors to (m, 4n) residuals (None: singular); the
    Jacobian is its forward difference, all 8 columns in one call.
    """
    r0 = resid(h[None])
    assert r0 is not None  # the caller evaluated h already
    r = r0[0]
    cost, w = _huber_cost(r, cfg.huber_px)
    lam, eps = 1e-3, 1e-7
    for _ in range(cfg.lm_iters):
        rj = resid(h + eps * np.eye(8))
        if rj is None:
            break
        J = ((rj - r) / eps).T
        A = J.T @ (J * w[:, None])
        g = J.T @ (w * r)
        improved = False
        for _try in range(6):
            try:
                step = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-12), -g)
            except np.linalg.LinAlgError:
                break
            rn = resid((h + step)[None])
            if rn is not None:
                c_new, w_new = _huber_cost(rn[0], cfg.huber_px)
                if c_new < cost:
                    h, r, w = h + step, rn[0], w_new
                    improved = cost - c_new > 1e-4 * cost
                    cost = c_new
                    lam = max(lam / 10.0, 1e-9)
                    break
            lam *= 10.0
        if not improved:
            break
    return h, cost


def refine_geometric(
    H: np.ndarray,
    src: np.ndarray,
    dst: np.ndarray,
    ref_corners: np.ndarray,
    config: RefineConfig | None = None,
    sigma: np.ndarray | None = None,
) -> StepResult:
    """Levenberg–Marquardt on the symmetric transfer error of the inliers.

    Args:
        H: (3, 3) homography reference → frame.
        src: (n, 2) inlier positions in the reference frame, pixels.
        dst: (n, 2) the same inliers in the frame, pixels.
        ref_corners: (4, 2) the object's corners in the reference frame (the corner bound).
        config: bounds (default :class:`RefineConfig`).
        sigma: (n,) relative position uncertainty of each inlier (e.g. its keypoint size),
            normalised here to a mean of 1; None: all equal.

    Returns:
        The :class:`StepResult`; ``before``/``after`` are RMS symmetric transfer errors, px
        (weighted by ``1 / sigma``).
    """
    cfg = config or RefineConfig()
    H0 = np.asarray(H, np.float64)
    src = np.asarray(src, np.float64).reshape(-1, 2)
    dst = np.asarray(dst, np.float64).reshape(-1, 2)
    n = src.shape[0]
    if n < 5 or not np.all(np.isfinite(H0)) or abs(H0[2, 2]) < 1e-12:
        return StepResult(H0, False, math.nan, math.nan, math.nan, "too_few_points")
    Ts, Td = _normaliser(src), _normaliser(dst)
    src_n = src @ Ts[:2, :2].T + Ts[:2, 2]
    dst_n = dst @ Td[:2, :2].T + Td[:2, 2]
    Hn = Td @ H0 @ np.linalg.inv(Ts)
    if abs(Hn[2, 2]) < 1e-12:
        return StepResult(H0, False, math.nan, math.nan, math.nan, "degenerate")
    h = (Hn / Hn[2, 2]).ravel()[:8]
    rel = np.ones(n) if sigma is None else np.asarray(sigma, np.float64).reshape(n)
    rel = np.maximum(rel, 1e-3) / max(float(np.mean(np.maximum(rel, 1e-3))), 1e-9)
    ks, kd = Ts[0, 0] * rel, Td[0, 0] * rel
    r0 = _sym_residuals(h[None], src_n, dst_n, ks, kd)
    if r0 is None:
        return StepResult(H0, False, math.nan, math.nan, math.nan, "degenerate")
    cost0 = _huber_cost(r0[0], cfg.huber_px)[0]
    h, cost = _lm(h, lambda hs: _sym_residuals(hs, src_n, dst_n, ks, kd), cfg)
    H1 = np.linalg.inv(Td) @ np.append(h, 1.0).reshape(3, 3) @ Ts
    H1 = H1 / H1[2, 2]
    before = math.sqrt(cost0 / (2 * n))
    after = math.sqrt(cost / (2 * n))
    shift, diag = corner_shift(H0, H1, np.asarray(ref_corners, np.float64))
    if not after < before:
        return StepResult(H0, False, before, after, shift, "no_gain")
    if not shift <= cfg.max_corner_shift * diag:
        return StepResult(H0, False, before, after, shift, "corner_shift")
    return StepResult(H1, True, before, after, shift)


def gray32(image: np.ndarray) -> np.ndarray:
    g = image if image.ndim == 2 else cv2.cvtColor(image[:, :, :3], cv2.COLOR_BGR2GRAY)
    return np.asarray(g, np.float32)


def _scaled(H: np.ndarray, s_ref: float, s_frame: float) -> np.ndarray:
    """H between images downscaled by s_ref (reference) and s_frame (frame)."""
    A = np.diag([s_frame, s_frame, 1.0])
    B = np.diag([1.0 / s_ref, 1.0 / s_ref, 1.0])
    return np.asarray(A @ H @ B)


def _correlation(ref: np.ndarray, frame: np.ndarray, H: np.ndarray, mask: np.ndarray) -> float:
    """ECC correlation of ``ref`` with the frame warped back onto it by H (NaN: no overlap)."""
    h, w = ref.shape
    warped = cv2.warpPerspective(
        frame, H, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderValue=0
    )
    valid = cv2.warpPerspective(
        np.full(frame.shape, 255, np.uint8),
        H,
        (w, h),
        flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
        borderValue=0,
    )
    m = (valid > 0) & (mask > 0)
    if int(m.sum()) < 64:
        return math.nan
    a = ref[m].astype(np.float64)
    b = warped[m].astype(np.float64)
    a -= a.mean()
    b -= b.mean()
    den = float(np.linalg.norm(a) * np.linalg.norm(b))
    return float(a @ b / den) if den > 1e-9 else math.nan


def _pyramids(
    ref: np.ndarray, mask: np.ndarray, img: np.ndarray, work: int, levels: int
) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray], int]:
    """Reference and mask pyramids down to ``work + levels``, the frame's from the working level.

    Returns:
        (reference levels, mask levels, frame levels, the working level actually reached).
    """
    refs: list[np.ndarray] = [ref]
    masks: list[np.ndarray] = [mask]
    for _ in range(work + levels):
        if min(refs[-1].shape) < 32:
            break
        refs.append(np.asarray(cv2.pyrDown(refs[-1])))
        size = refs[-1].shape[::-1]
        masks.append(np.asarray(cv2.resize(masks[-1], size, interpolation=cv2.INTER_NEAREST)))
    work = min(work, len(refs) - 1)
    frames: list[np.ndarray] = [img]
    for _ in range(len(refs) - 1 - work):
        frames.append(np.asarray(cv2.pyrDown(frames[-1])))
    return refs, masks, frames, work


def _ecc_levels(
    Hc: np.ndarray,
    refs: list[np.ndarray],
    masks: list[np.ndarray],
    frames: list[np.ndarray],
    work: int,
    cfg: RefineConfig,
    t0: float,
) -> np.ndarray | None:
    """ECC from the coarsest level to the working one: the crop → frame homography, or None."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, cfg.ecc_iters, cfg.ecc_eps)
    Hw = Hc.copy()
    for level in range(len(refs) - 1, work - 1, -1):
        if (time.perf_counter() - t0) * 1e3 > cfg.photometric_budget_ms:
            break
        s_ref, s_frame = 0.5**level, 0.5 ** (level - work)
        warp = _scaled(Hw, s_ref, s_frame).astype(np.float32)
        warp /= warp[2, 2]
        fr = frames[level - work]
        valid = np.full(fr.shape, 255, np.uint8)
        try:
            _rho, found = cv2.findTransformECCWithMask(
                refs[level], fr, masks[level], valid, warp, cv2.MOTION_HOMOGRAPHY, crit,
                cfg.ecc_blur,
            )  # fmt: skip
        except cv2.error as exc:
            msg = str(exc).splitlines()[-1][:80] if str(exc) else ""
            logger.debug("event=ecc_failed level=%d reason=%s", level, msg)
            return None
        Hw = _scaled(np.asarray(found, np.float64), 1.0 / s_ref, 1.0 / s_frame)
        if not np.all(np.isfinite(Hw)) or abs(Hw[2, 2]) < 1e-12:
            return None
        Hw = Hw / Hw[2, 2]
    return Hw


def refine_photometric(
    H: np.ndarray,
    reference: np.ndarray,
    frame: np.ndarray,
    ref_corners: np.ndarray,
    config: RefineConfig | None = None,
) -> StepResult:
    """ECC alignment of the reference image to the frame, coarse to fine, on the quad's region.

    The working level is the pyramid level of the reference whose scale is nearest the object's
    scale in the frame (finer reference detail would not be in the frame); up to
    ``ecc_levels`` coarser levels run first.

    Args:
        H: (3, 3) homography reference → frame (e.g. after :func:`refine_geometric`).
        reference: the reference frame's image (gray or BGR), in the pixels H maps from.
        frame: the frame (gray or BGR).
        ref_corners: (4, 2) the object's corners in the reference image.
        config: iterations, budget and bounds (default :class:`RefineConfig`).

    Returns:
        The :class:`StepResult`; ``before``/``after`` are ECC correlations (higher is better).
    """
    cfg = config or RefineConfig()
    t0 = time.perf_counter()
    H0 = np.asarray(H, np.float64)
    corners = np.asarray(ref_corners, np.float64).reshape(4, 2)
    # The quad's region only: crop the reference to the corners' box and mask outside them.
    x0, y0 = np.floor(corners.min(axis=0)).astype(int)
    x1, y1 = np.ceil(corners.max(axis=0)).astype(int)
    rh, rw = reference.shape[:2]
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, rw - 1), min(y1, rh - 1)
    if x1 - x0 < 16 or y1 - y0 < 16 or not np.all(np.isfinite(H0)):
        return StepResult(H0, False, math.nan, math.nan, math.nan, "too_small")
    ref = gray32(reference)[y0 : y1 + 1, x0 : x1 + 1]
    shift_ref = np.array([[1.0, 0.0, x0], [0.0, 1.0, y0], [0.0, 0.0, 1.0]])
    Hc = H0 @ shift_ref  # crop pixels → frame pixels
    mask = np.zeros(ref.shape, np.uint8)
    cv2.fillConvexPoly(mask, np.round(corners - [x0, y0]).astype(np.int32), 255)
    img = gray32(frame)
    quad = project(H0, corners)
    scale = math.sqrt(
        max(abs(cv2.contourArea(quad.astype(np.float32))), 1.0)
        / max(abs(cv2.contourArea(corners.astype(np.float32))), 1.0)
    )
    work = int(np.clip(round(-math.log2(max(scale, 1e-6))), 0, 4))
    refs, masks, frames, work = _pyramids(ref, mask, img, work, cfg.ecc_levels)
    # Level l of the reference pairs with frame level l - work (both halve per level).
    s_work = 0.5**work
    before = _correlation(refs[work], img, _scaled(Hc, s_work, 1.0), masks[work])
    if not math.isfinite(before):
        return StepResult(H0, False, before, math.nan, math.nan, "no_overlap")
    Hw = _ecc_levels(Hc, refs, masks, frames, work, cfg, t0)
    if Hw is None:
        return StepResult(H0, False, before, math.nan, math.nan, "ecc_failed")
    H1 = Hw @ np.linalg.inv(shift_ref)
    H1 = H1 / H1[2, 2]
    after = _correlation(refs[work], img, _scaled(Hw, s_work, 1.0), masks[work])
    shift, diag = corner_shift(H0, H1, corners)
    if not math.isfinite(after) or after < cfg.min_correlation:
        return StepResult(H0, False, before, after, shift, "low_correlation")
    if not after > before:
        return StepResult(H0, False, before, after, shift, "no_gain")
    if not shift <= cfg.max_corner_shift * diag:
        return StepResult(H0, False, before, after, shift, "corner_shift")
    return StepResult(H1, True, before, after, shift)


def refine_detection(
    det: Detection2D,
    config: RefineConfig | None = None,
    *,
    reference: np.ndarray | None = None,
    frame: np.ndarray | None = None,
    sizes: np.ndarray | None = None,
) -> Detection2D:
    """A detection with its homography refined (LM, then photometric where both images are given).

    Args:
        det: a verified detection (``inlier_ref_xy`` and ``inlier_xy`` set).
        config: which steps and their bounds (default :class:`RefineConfig`).
        reference: the reference frame's image of ``det.homography`` (None: no photometric step).
        frame: the frame the detection was made in (None: no photometric step).
        sizes: (n,) the inliers' keypoint sizes in the frame, pixels (their LM weights).

    Returns:
        A copy with the refined ``homography`` and ``corners_px``, or ``det`` itself when no
        step was accepted.
    """
    cfg = config or RefineConfig()
    H0 = np.asarray(det.homography, np.float64)
    try:
        ref_corners = project(np.linalg.inv(H0), np.asarray(det.corners_px, np.float64))
    except np.linalg.LinAlgError:
        return det
    H = H0
    if cfg.geometric and det.inlier_ref_xy.shape[0] == det.inlier_xy.shape[0]:
        g = refine_geometric(H, det.inlier_ref_xy, det.inlier_xy, ref_corners, cfg, sigma=sizes)
        logger.debug(
            "event=refine step=lm label=%s accepted=%s before_px=%.3f after_px=%.3f reason=%s",
            det.label, g.accepted, g.before, g.after, g.reason,
        )  # fmt: skip
        H = g.homography
    if cfg.photometric and reference is not None and frame is not None:
        # Imported here: align builds on this module's helpers.
        from .align import align_direct

        step = align_direct if cfg.photometric_method == "direct" else refine_photometric
        p = step(H, reference, frame, ref_corners, cfg)
        logger.debug(
            "event=refine step=photometric label=%s accepted=%s before=%.4f after=%.4f reason=%s",
            det.label, p.accepted, p.before, p.after, p.reason,
        )  # fmt: skip
        H = p.homography
    if H is H0:
        return det
    return replace(det, homography=H, corners_px=project(H, ref_corners))


def refine_all(
    dets: list[Detection2D],
    config: RefineConfig | None,
    frame_sizes: np.ndarray,
    timings: dict[str, float] | None = None,
) -> list[Detection2D]:
    """The detector's step: every detection refined geometrically (None: unchanged).

    Args:
        dets: the detections of one frame.
        config: the detector's :class:`RefineConfig` (None: refinement off).
        frame_sizes: (N,) keypoint sizes of the frame's features, pixels.
        timings: when given, the milliseconds spent are added to its ``refine`` entry.

    Returns:
        The detections, refined where a step was accepted.
    """
    t0 = time.perf_counter()
    out = dets
    if config is not None:
        out = [refine_detection(d, config, sizes=frame_sizes[d.inlier_rows]) for d in dets]
    if timings is not None:
        timings["refine"] = timings.get("refine", 0.0) + (time.perf_counter() - t0) * 1e3
    return out
