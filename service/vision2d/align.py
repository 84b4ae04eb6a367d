"""Robust direct alignment of a reference image to a frame: the photometric refinement step.

The homography is refined on frame pixels inside the detected quadrilateral: each pixel's
intensity is compared with the reference image sampled where the homography sends it
(forward additive Gauss–Newton, Baker & Matthews 2004), with an affine intensity model (gain,
offset) and Huber weights, so that an occluder, a highlight or blended background pixels at
the border are down-weighted instead of dragging the corners (ECC, ``cv2.findTransformECC``,
weighs every pixel alike: see :func:`.refine.refine_photometric`). Sampling the reference at
the frame's pixels, rather than warping the frame onto the reference, interpolates the sharp,
larger reference image, not the frame: it does not smooth the frame a second time (the bias
the ECC result shows on exact renders, docs/RESULTS.md). The pixels are a fixed sample of
the strongest gradients (at most ``lk_points``), coarse to fine: first on both images blurred,
then on them as they are.
"""

from __future__ import annotations

import math
import time

import cv2
import numpy as np

from .refine import RefineConfig, StepResult, corner_shift, gray32, project


def _sample(img: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``img`` (H, W) or (H, W, C) at (N, 2) positions: (N,) or (N, C)."""
    m = p.astype(np.float32).reshape(1, -1, 2)
    out = cv2.remap(img, m[..., 0], m[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.asarray(out, np.float64).reshape(p.shape[0], -1).squeeze(-1) if out.ndim == 2 else (
        np.asarray(out, np.float64).reshape(p.shape[0], -1))  # fmt: skip


def _with_gradients(ref: np.ndarray) -> np.ndarray:
    """(H, W, 3) float32: the image and its central-difference gradients along u and v."""
    gx = cv2.filter2D(ref, cv2.CV_32F, np.array([[-0.5, 0.0, 0.5]], np.float32))
    gy = cv2.filter2D(ref, cv2.CV_32F, np.array([[-0.5], [0.0], [0.5]], np.float32))
    return np.asarray(cv2.merge([ref.astype(np.float32), gx, gy]))


def _crop(image: np.ndarray, quad: np.ndarray, margin: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(gray float32 crop of ``image`` round ``quad`` within the image, its (u, v) origin)."""
    h, w = image.shape[:2]
    lo = np.clip(np.floor(quad.min(axis=0)).astype(int) - margin, 0, [w, h])
    hi = np.clip(np.ceil(quad.max(axis=0)).astype(int) + margin + 1, 0, [w, h])
    if np.any(hi - lo < 1):
        return np.zeros((0, 0), np.float32), lo
    return gray32(image[lo[1] : hi[1], lo[0] : hi[0]]), lo


def _points(crop: np.ndarray, quad: np.ndarray, cfg: RefineConfig) -> np.ndarray:
    """Pixels of ``crop`` to align on: inside the quad (in crop pixels) away from its edges,
    every second row and column, the strongest ``lk_points`` Sobel gradients."""
    if min(crop.shape) < 16:
        return np.zeros((0, 2))
    sub = crop[::2, ::2]
    mag = cv2.magnitude(
        cv2.Sobel(crop, cv2.CV_32F, 1, 0, ksize=3)[::2, ::2],
        cv2.Sobel(crop, cv2.CV_32F, 0, 1, ksize=3)[::2, ::2],
    )
    poly = np.zeros(sub.shape, np.uint8)
    cv2.fillConvexPoly(poly, np.round(quad / 2.0).astype(np.int32), 255)
    # Keep off the object's outline and the image border: those pixels blend in the background.
    mask = np.asarray(cv2.erode(poly, np.ones((4, 4), np.uint8)))
    mask[[0, -1], :] = 0
    mask[:, [0, -1]] = 0
    g = np.where(mask > 0, mag, 0.0).ravel()
    n = min(cfg.lk_points, g.size - 1)
    keep = np.argpartition(-g, n)[:n]
    keep = keep[g[keep] > cfg.lk_min_gradient]
    ys, xs = np.divmod(keep, sub.shape[1])
    return np.stack([2 * xs, 2 * ys], axis=1).astype(np.float64)


def _huber_w(r: np.ndarray, scale: float) -> np.ndarray:
    a = np.abs(r)
    return np.where(a <= scale, 1.0, scale / np.maximum(a, 1e-12))


def _huber(r: np.ndarray, scale: float) -> float:
    a = np.abs(r)
    return float(np.sum(np.where(a <= scale, a * a, 2.0 * scale * a - scale * scale)))


def _fit_gain(t: np.ndarray, i: np.ndarray, w: np.ndarray) -> tuple[float, float]:
    """Weighted least-squares gain and offset with ``i ≈ a t + b``."""
    sw = max(float(w.sum()), 1e-12)
    mt, mi = float(w @ t) / sw, float(w @ i) / sw
    var = float(w @ ((t - mt) ** 2))
    a = float(w @ ((t - mt) * (i - mi))) / var if var > 1e-9 else 1.0
    return a, mi - a * mt


class _Problem:
    """Residuals and Jacobian of one alignment level (normalised frame → reference homography).

    ``ref3`` is the reference and its gradients (:func:`_with_gradients`), ``offset`` the
    reference pixel of its (0, 0) (a crop), ``ival`` the frame's values at the pixels ``x``.
    """

    def __init__(
        self, ref3: np.ndarray, offset: np.ndarray, ival: np.ndarray, x: np.ndarray, G: np.ndarray
    ) -> None:
        self.ref3 = ref3
        self.offset = offset
        self.ival = ival
        c = x.mean(axis=0)
        s = math.sqrt(2.0) / max(float(np.mean(np.linalg.norm(x - c, axis=1))), 1e-9)
        self.Nf = np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])
        self.xn = np.column_stack([(x - c) * s, np.ones(len(x))])
        Gn = G @ np.linalg.inv(self.Nf)
        self.g0 = (Gn / Gn[2, 2]).ravel()[:8]

    def homography(self, g: np.ndarray) -> np.ndarray:
        return np.asarray(np.append(g, 1.0).reshape(3, 3) @ self.Nf)

    def values(self, g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(the reference's values at the warped pixels (N,), the Jacobian (N, 8) for gain 1)."""
        q = self.xn @ np.append(g, 1.0).reshape(3, 3).T
        q3 = np.where(np.abs(q[:, 2]) < 1e-12, 1e-12, q[:, 2])
        p = q[:, :2] / q3[:, None]
        v = _sample(self.ref3, p - self.offset)
        tx, ty = v[:, 1], v[:, 2]
        x1, x2, one = self.xn[:, 0] / q3, self.xn[:, 1] / q3, 1.0 / q3
        J = np.empty((p.shape[0], 8))
        J[:, 0], J[:, 1], J[:, 2] = tx * x1, tx * x2, tx * one
        J[:, 3], J[:, 4], J[:, 5] = ty * x1, ty * x2, ty * one
        tp = tx * p[:, 0] + ty * p[:, 1]
        J[:, 6], J[:, 7] = -tp * x1, -tp * x2
        return v[:, 0], J


def _solve_level(prob: _Problem, g: np.ndarray, cfg: RefineConfig, iters: int) -> np.ndarray:
    """Gauss–Newton with IRLS Huber weights; returns the refined 8 parameters."""
    for _ in range(iters):
        t, Jg = prob.values(g)
        a, b = _fit_gain(t, prob.ival, np.ones_like(t))
        r = a * t + b - prob.ival
        scale = max(1.4826 * float(np.median(np.abs(r))), 1.0) * cfg.lk_huber
        w = _huber_w(r, scale)
        J = np.column_stack([Jg * a, t, np.ones_like(t)])
        A = J.T @ (J * w[:, None])
        rhs = -(J.T @ (w * r))
        try:
            step = np.linalg.solve(A + 1e-6 * np.diag(np.diag(A) + 1e-9), rhs)
        except np.linalg.LinAlgError:
            break
        g = g + step[:8]
        if float(np.abs(step[:8]).max()) < 1e-5:
            break
    return g


def _robust_cost(t: np.ndarray, ival: np.ndarray, scale: float) -> tuple[float, float]:
    """(Huber cost with the best gain/offset, normalised cross-correlation) of reference values
    ``t`` against the frame's ``ival``."""
    a, b = _fit_gain(t, ival, np.ones_like(t))
    r = a * t + b - ival
    for _ in range(2):  # the gain of the inliers, not of an occluder
        a, b = _fit_gain(t, ival, _huber_w(r, scale))
        r = a * t + b - ival
    tc, ic = t - t.mean(), ival - ival.mean()
    den = float(np.linalg.norm(tc) * np.linalg.norm(ic))
    return _huber(r, scale), (float(tc @ ic) / den if den > 1e-9 else 0.0)


def align_direct(
    H: np.ndarray,
    reference: np.ndarray,
    frame: np.ndarray,
    ref_corners: np.ndarray,
    config: RefineConfig | None = None,
) -> StepResult:
    """Refine H (reference → frame) by robust direct alignment on the quad's pixels.

    Args:
        H: (3, 3) homography reference → frame.
        reference: the reference image (gray or BGR) in the pixels H maps from.
        frame: the frame (gray or BGR).
        ref_corners: (4, 2) the object's corners in the reference image.
        config: points, iterations, budget and bounds (default :class:`RefineConfig`).

    Returns:
        The :class:`StepResult`; ``before``/``after`` are the robust (Huber) photometric cost
        per pixel, grey levels² (lower is better).
    """
    cfg = config or RefineConfig()
    t0 = time.perf_counter()
    H0 = np.asarray(H, np.float64)
    corners = np.asarray(ref_corners, np.float64).reshape(4, 2)
    try:
        G0 = np.linalg.inv(H0)
    except np.linalg.LinAlgError:
        return StepResult(H0, False, math.nan, math.nan, math.nan, "degenerate")
    quad = project(H0, corners)
    # Only the region the quad covers is converted, blurred and differentiated (both images).
    fcrop, lo_f = _crop(frame, quad)
    rcrop, lo_r = _crop(reference, corners)
    xc = _points(fcrop, quad - lo_f, cfg) if min(rcrop.shape) >= 16 else np.zeros((0, 2))
    if xc.shape[0] < cfg.lk_min_points:
        return StepResult(H0, False, math.nan, math.nan, math.nan, "flat")
    x = xc + lo_f
    ival0 = fcrop[xc[:, 1].astype(int), xc[:, 0].astype(int)].astype(np.float64)
    fine = _Problem(_with_gradients(rcrop), lo_r.astype(np.float64), ival0, x, G0)
    t, _J = fine.values(fine.g0)
    r0 = t - fine.ival
    scale = max(1.4826 * float(np.median(np.abs(r0 - np.median(r0)))), 1.0) * cfg.lk_huber
    before, _ncc0 = _robust_cost(t, fine.ival, scale)
    g = fine.g0
    # Coarse to fine: the same pixels on both images blurred (a wider basin), then as they are.
    s = math.sqrt(abs(cv2.contourArea(quad.astype(np.float32))) / max(
        abs(cv2.contourArea(corners.astype(np.float32))), 1.0))  # fmt: skip
    for sigma in cfg.lk_blur_px:
        if (time.perf_counter() - t0) * 1e3 > cfg.photometric_budget_ms:
            break
        if sigma > 0:
            rb = cv2.GaussianBlur(rcrop, (0, 0), sigma / max(s, 1e-3))
            fb = cv2.GaussianBlur(fcrop, (0, 0), sigma)
            ival = fb[xc[:, 1].astype(int), xc[:, 0].astype(int)].astype(np.float64)
            prob = _Problem(_with_gradients(rb), fine.offset, ival, x, G0)
        else:
            prob = fine
        g = _solve_level(prob, g, cfg, cfg.lk_iters)
    if not np.all(np.isfinite(g)):
        return StepResult(H0, False, before, math.nan, math.nan, "diverged")
    G1 = fine.homography(g)
    try:
        H1 = np.linalg.inv(G1)
    except np.linalg.LinAlgError:
        return StepResult(H0, False, before, math.nan, math.nan, "degenerate")
    H1 = H1 / H1[2, 2]
    after, ncc = _robust_cost(fine.values(g)[0], fine.ival, scale)
    n = x.shape[0]
    shift, diag = corner_shift(H0, H1, corners)
    if ncc < cfg.min_correlation:
        return StepResult(H0, False, before / n, after / n, shift, "low_correlation")
    if not after < before:
        return StepResult(H0, False, before / n, after / n, shift, "no_gain")
    if not shift <= cfg.max_corner_shift * diag:
        return StepResult(H0, False, before / n, after / n, shift, "corner_shift")
    return StepResult(H1, True, before / n, after / n, shift)
