"""Kinect v1 depth noise (axial, lateral, disparity quantization, dropout) and colour effects."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class KinectNoise:
    """Depth-noise model of a Kinect v1 / structured-light sensor.

    Axial noise follows Nguyen, Izadi & Lovell (2012): sigma_z(z) = a + b (z - z0)^2. The sensor
    measures disparity in 1/`subpixel` pixel steps, so depth comes out quantized with step
    dz = z^2 / (f b subpixel). Gaussian noise of std sqrt(sigma_z^2 - dz^2/12 - unit^2/12) is
    added *before* quantizing (and before rounding to `depth_unit_m`) so the total error std
    matches sigma_z(z). Lateral noise resamples every pixel from a neighbour offset by a rounded
    Gaussian shift. Readings are dropped outside [min_range_m, max_range_m], in the projector's
    shadow, at grazing incidence, along depth discontinuities (with probability
    edge_dropout_prob) and at random (random_dropout_prob).

    Attributes:
        sigma_a_m: constant term a of sigma_z, metres.
        sigma_b_per_m: quadratic coefficient b of sigma_z, 1/metre (sigma_z in metres).
        sigma_z0_m: z0 of sigma_z, metres.
        lateral_sigma_px: std of the per-pixel resampling shift, pixels.
        lateral_max_px: largest shift, pixels.
        baseline_m: projector-to-IR-camera baseline, metres.
        focal_px: IR camera focal length used for disparity, pixels.
        subpixel: disparity steps per pixel (Kinect v1: 8).
        depth_unit_m: output unit (1 mm: uint16 millimetres).
        min_range_m: no reading closer than this, metres.
        max_range_m: no reading farther than this, metres.
        edge_jump_m: depth jump at 1 m that marks a discontinuity; scaled with z^2, i.e. a
            constant disparity jump, which is what the sensor's correlation window sees.
        edge_window_px: side of the neighbourhood searched for a jump, pixels.
        edge_dropout_prob: probability that a discontinuity pixel has no reading.
        random_dropout_prob: probability that any pixel has no reading.
        projector_shadow: drop pixels the projector cannot see (left of foreground edges; the
            projector sits baseline_m to the camera's right).
        shadow_tolerance_px: disparity margin before a nearer surface counts as a shadow
            caster, pixels.
        max_incidence_deg: no reading where the ray meets the surface more obliquely.
        registration_offset_m: the colour camera's offset from the IR camera toward the
            projector, metres. Depth registered to the colour camera (what the frames carry)
            keeps a shadow of width f (b - offset) (1/z_near - 1/z_far) beside near surfaces
            and loses the points the IR camera cannot see from offset to its side on the other
            side of them. 0 (default): depth rendered in the IR camera's own view.
        dark_albedo: surfaces whose grey albedo (0..1) is below this lose readings (they
            return too little of the projector's pattern); 0 = off.
        dark_dropout_prob: probability that a dark-surface pixel has no reading.
        specular_dropout_prob: probability that a pixel of a specular material has no
            reading (the pattern is reflected away).
        dropout_blob_px: size of the patches in which dark, specular and edge dropouts come
            (they are spatially coherent on real frames), pixels; 0 = per pixel.
        flying_pixel_prob: probability that a discontinuity pixel reads a depth between the
            two surfaces (a flying pixel) instead of either.
        smooth_holes: remove lone readings and lone holes from the shadow, dark, specular and
            grazing holes after the lateral resampling: real frames have almost none.
    """

    sigma_a_m: float = 0.0012
    sigma_b_per_m: float = 0.0019
    sigma_z0_m: float = 0.4
    lateral_sigma_px: float = 0.8
    lateral_max_px: int = 2
    baseline_m: float = 0.075
    focal_px: float = 580.0
    subpixel: int = 8
    depth_unit_m: float = 0.001
    min_range_m: float = 0.5
    max_range_m: float = 4.5
    edge_jump_m: float = 0.03
    edge_window_px: int = 3
    edge_dropout_prob: float = 0.7
    random_dropout_prob: float = 0.002
    projector_shadow: bool = True
    shadow_tolerance_px: float = 0.5
    max_incidence_deg: float = 82.0
    registration_offset_m: float = 0.0
    dark_albedo: float = 0.0
    dark_dropout_prob: float = 0.0
    specular_dropout_prob: float = 0.0
    dropout_blob_px: float = 0.0
    flying_pixel_prob: float = 0.0
    smooth_holes: bool = False

    @classmethod
    def fitted_to_real(cls) -> KinectNoise:
        """The model with the artefacts fitted to the real Kinect frames (bench kinect).

        The defaults leave every existing render unchanged; this preset adds what
        `perception bench kinect` measured on the real frames of ../shared/data/real: the
        shadow of registered depth (about half the IR-camera theory on each side), dropouts
        on dark and specular surfaces, and edge dropouts in patches rather than salt and
        pepper (see docs/RESULTS.md, "Kinect artefacts: real and synthetic").
        """
        return cls(
            registration_offset_m=0.035,
            dark_albedo=0.25,
            dark_dropout_prob=0.9,
            specular_dropout_prob=0.5,
            dropout_blob_px=4.0,
            edge_dropout_prob=0.1,
            random_dropout_prob=0.0005,
            max_range_m=8.0,  # the real corridor frame reads to 6.1 m (95th percentile)
            # The real frames show no flying pixels (bench kinect: none in ~10^4 edge-band
            # pixels): their driver drops mixed readings; the mechanism stays for other sensors.
            flying_pixel_prob=0.0,
            smooth_holes=True,
        )

    @property
    def uses_surface(self) -> bool:
        """Whether apply needs the per-pixel albedo and specular maps."""
        return (self.dark_albedo > 0 and self.dark_dropout_prob > 0) or (
            self.specular_dropout_prob > 0
        )

    def sigma_z(self, z_m: np.ndarray | float) -> np.ndarray:
        """Total axial noise std at depth z.

        Args:
            z_m: depth(s), metres.

        Returns:
            sigma_z(z), metres, same shape.
        """
        z = np.asarray(z_m, dtype=np.float64)
        return self.sigma_a_m + self.sigma_b_per_m * (z - self.sigma_z0_m) ** 2

    def quantization_step(self, z_m: np.ndarray | float) -> np.ndarray:
        """Depth step between neighbouring disparity levels, dz = z^2 / (f b subpixel), metres."""
        z = np.asarray(z_m, dtype=np.float64)
        return z**2 / (self.focal_px * self.baseline_m * self.subpixel)

    def pre_quantization_sigma(self, z_m: np.ndarray | float) -> np.ndarray:
        """Std of the Gaussian added before quantizing, so that the total std is sigma_z."""
        var = (
            self.sigma_z(z_m) ** 2
            - self.quantization_step(z_m) ** 2 / 12.0
            - self.depth_unit_m**2 / 12.0
        )
        return np.sqrt(np.maximum(var, 0.0))

    def apply(
        self,
        depth_m: np.ndarray,
        rng: np.random.Generator,
        *,
        cos_incidence: np.ndarray | None = None,
        fx_px: float | None = None,
        albedo: np.ndarray | None = None,
        specular: np.ndarray | None = None,
    ) -> np.ndarray:
        """Turn a clean depth image into what the sensor would report.

        Random numbers come from one draw of 16-bit words per pixel and purpose: the lateral
        shift (8 bits per axis through the rounded Gaussian's CDF), the axial Gaussian (through
        a 65536-entry inverse-CDF table, i.e. a Gaussian quantized to 1/65536 in probability)
        and the dropout decision.

        Args:
            depth_m: (H, W) float32 clean depth along the optical axis, metres; NaN = no hit.
            rng: random generator (the caller seeds it per frame).
            cos_incidence: (H, W) |cos| of the angle between ray and surface normal, or None.
            fx_px: focal length of the output image, pixels, for the shadow width (defaults to
                focal_px).
            albedo: (H, W) grey albedo of the surface hit, 0..1 (dark-surface dropouts).
            specular: (H, W) bool, the surface hit is specular.

        Returns:
            (H, W) uint16 depth in depth_unit_m (millimetres by default); 0 = no reading.
        """
        f32 = np.float32
        z = np.asarray(depth_m, dtype=f32)
        h, w = z.shape
        hit = np.isfinite(z)
        fb = f32(self.focal_px * self.baseline_m)
        z_safe = np.where(hit, z, f32(1.0))
        disp = fb / z_safe
        disp[~hit] = 0.0
        words = np.frombuffer(rng.bytes(6 * h * w), np.uint16).reshape(3, h, w)

        extra = _Extra(self, rng, h, w) if self._has_extras() else None
        code = self._state_code(hit, disp, fb, extra, cos_incidence, fx_px, albedo, specular)

        # Lateral noise: every pixel reads a neighbour's depth and state.
        if self.lateral_sigma_px > 0 and self.lateral_max_px > 0:
            m = self.lateral_max_px
            wp = w + 2 * m
            flat = np.take(self._lateral_table(wp), words[0]) + self._lateral_base(h, w)
            zp = cv2.copyMakeBorder(z_safe, m, m, m, m, cv2.BORDER_REPLICATE)
            cp = cv2.copyMakeBorder(code, m, m, m, m, cv2.BORDER_REPLICATE)
            z_safe = np.take(zp.reshape(-1), flat)
            code = np.take(cp.reshape(-1), flat)
        drop = (code & 1) != 0
        edge = (code & 2) != 0
        if self.smooth_holes:
            drop = _despeckle(drop, (code & 4) != 0)

        sigma = self._pre_sigma32(z_safe)
        sigma *= np.take(_gaussian_table(), words[1])
        noisy = z_safe + sigma
        # Quantize in disparity (1/subpixel px steps), then round to the output unit.
        fbs = fb * f32(self.subpixel)
        d_sub = np.rint(fbs / np.maximum(noisy, f32(1e-3)))
        np.maximum(d_sub, f32(1.0), out=d_sub)
        zq = fbs / d_sub
        u = words[2]
        if extra is not None and self.dropout_blob_px > 0:
            drop |= edge & extra.patches(self.edge_dropout_prob)
        else:
            drop |= edge & (u < round(self.edge_dropout_prob * 65536))
        if extra is not None and self.flying_pixel_prob > 0:
            zq = extra.flying(zq, edge, disp, self.flying_pixel_prob)
        drop |= u >= 65536 - round(self.random_dropout_prob * 65536)
        drop |= zq < f32(self.min_range_m)
        drop |= zq > f32(self.max_range_m)
        zq *= f32(1.0 / self.depth_unit_m)
        np.rint(zq, out=zq)
        np.minimum(zq, f32(65535.0), out=zq)
        zq[drop] = 0.0
        return zq.astype(np.uint16)

    def _state_code(
        self,
        hit: np.ndarray,
        disp: np.ndarray,
        fb: np.float32,
        extra: _Extra | None,
        cos_incidence: np.ndarray | None,
        fx_px: float | None,
        albedo: np.ndarray | None,
        specular: np.ndarray | None,
    ) -> np.ndarray:
        """Per-pixel state before lateral resampling: bit 0 = no reading, bit 1 =
        discontinuity, bit 2 (smooth_holes) = no surface hit."""
        f32 = np.float32
        drop = ~hit
        if self.projector_shadow:
            d_out = disp * f32((fx_px or self.focal_px) / self.focal_px)
            drop |= self._registered_shadow(d_out)
        if extra is not None:
            drop |= extra.surface_drop(albedo, specular)
        if cos_incidence is not None and self.max_incidence_deg < 90.0:
            cos_min = f32(math.cos(math.radians(self.max_incidence_deg)))
            drop |= ~(cos_incidence >= cos_min)  # NaN counts as grazing
        code = drop.view(np.uint8)
        if self.smooth_holes:
            code = code | np.left_shift((~hit).view(np.uint8), np.uint8(2))
        if self.edge_window_px > 1 and (self.edge_dropout_prob > 0 or self.flying_pixel_prob > 0):
            k = np.ones((self.edge_window_px, self.edge_window_px), np.uint8)
            spread = np.subtract(cv2.dilate(disp, k), cv2.erode(disp, k))
            jump = (spread > fb * f32(self.edge_jump_m)).view(np.uint8)
            code = np.bitwise_or(code, np.left_shift(jump, np.uint8(1)))
        return code

    def _has_extras(self) -> bool:
        """Whether any of the artefacts beyond the original model is on (they draw more
        random numbers, after the original ones, so the original ones never change)."""
        return self.uses_surface or self.dropout_blob_px > 0 or self.flying_pixel_prob > 0

    def _registered_shadow(self, disp: np.ndarray) -> np.ndarray:
        """The projector's shadow, and with a registration offset the colour view's occlusion.

        Args:
            disp: (H, W) float32 disparity over the full baseline, output pixels.
        """
        off = self.registration_offset_m
        if off <= 0:
            return self._shadow(disp)
        f32 = np.float32
        shadow = self._shadow(disp * f32(1.0 - off / self.baseline_m))
        # The IR camera sits `off` to the colour camera's far side from the projector: what it
        # cannot see is a shadow on the other side of near surfaces (mirror the image).
        hidden = self._shadow(np.ascontiguousarray(disp[:, ::-1]) * f32(off / self.baseline_m))
        return shadow | hidden[:, ::-1]

    def _pre_sigma32(self, z: np.ndarray) -> np.ndarray:
        """float32 version of pre_quantization_sigma for a depth image."""
        f32 = np.float32
        dz = z - f32(self.sigma_z0_m)
        sz = dz * dz
        sz *= f32(self.sigma_b_per_m)
        sz += f32(self.sigma_a_m)
        q = z * z
        q *= f32(1.0 / (self.focal_px * self.baseline_m * self.subpixel))
        var = sz * sz
        var -= q * q * f32(1.0 / 12.0)
        var -= f32(self.depth_unit_m**2 / 12.0)
        np.maximum(var, f32(0.0), out=var)
        return np.sqrt(var, out=var)

    def _lateral_thresholds(self) -> list[float]:
        """CDF cut points of round(N(0, lateral_sigma_px)) clipped to +-lateral_max_px."""
        m, sd = self.lateral_max_px, self.lateral_sigma_px
        return [0.5 * (1.0 + math.erf((k + 0.5) / (sd * math.sqrt(2.0)))) for k in range(-m, m)]

    def _lateral_table(self, padded_width: int) -> np.ndarray:
        """(65536,) int32 flat offsets in a padded image: high byte -> row, low byte -> column."""
        return _lateral_table(self.lateral_sigma_px, self.lateral_max_px, padded_width)

    def _lateral_base(self, h: int, w: int) -> np.ndarray:
        """(H, W) int32 flat index of each pixel in the image padded by lateral_max_px."""
        return _padded_base(h, w, self.lateral_max_px)

    def _shadow(self, disp: np.ndarray) -> np.ndarray:
        """Pixels the projector (baseline_m to the camera's right) cannot illuminate.

        Each hit pixel at column u with disparity D = f b / z lands in the projector's image at
        column p = u - D (same row, rectified geometry). A disparity z-buffer in projector
        space keeps the nearest surface per projector pixel; a point is in shadow when a
        nearer surface (larger D by more than `shadow_tolerance_px`) owns its projector pixel.

        Args:
            disp: (H, W) float32 disparity in output pixels, 0 where nothing was hit.
        """
        h, w = disp.shape
        shift = int(np.ceil(float(disp.max()))) + 2
        wp = w + shift
        pcol = np.arange(w, dtype=np.float32)[None, :] + np.float32(shift)
        pcol = pcol - disp
        idx = np.rint(pcol).astype(np.int32)
        idx += (np.arange(h, dtype=np.int32) * wp)[:, None]
        zbuf = np.zeros(h * wp, np.float32)
        np.maximum.at(zbuf, idx.reshape(-1), disp.reshape(-1))
        owner = np.take(zbuf, idx)
        owner -= disp
        return owner > np.float32(self.shadow_tolerance_px)


class _Extra:
    """The random draws of the artefacts beyond the original model (dark, specular, patches,
    flying pixels), taken from the generator after the original ones."""

    def __init__(self, model: KinectNoise, rng: np.random.Generator, h: int, w: int) -> None:
        self.model = model
        self.h, self.w = h, w
        self._field = self._smooth(rng.random((h, w), dtype=np.float32), model.dropout_blob_px)
        self._u = rng.random((h, w), dtype=np.float32)

    @staticmethod
    def _smooth(white: np.ndarray, blob_px: float) -> np.ndarray:
        """A uniform(0, 1) field whose values come in patches of about blob_px pixels."""
        if blob_px <= 0:
            return white
        h, w = white.shape
        s = max(1, round(blob_px))
        coarse = cv2.resize(white, (max(2, w // s + 1), max(2, h // s + 1)),
                            interpolation=cv2.INTER_NEAREST)  # fmt: skip
        up = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_LINEAR)
        # Back to uniform marginals (rank transform), so probabilities keep their meaning.
        ranks = np.empty(up.size, np.float32)
        ranks[np.argsort(up, axis=None, kind="stable")] = (
            np.arange(up.size, dtype=np.float32) + np.float32(0.5)
        ) / np.float32(up.size)
        return ranks.reshape(h, w)

    def patches(self, prob: float) -> np.ndarray:
        """(H, W) bool: a patchy selection of about `prob` of the pixels."""
        return self._field < np.float32(prob)

    def surface_drop(self, albedo: np.ndarray | None, specular: np.ndarray | None) -> np.ndarray:
        """Dropouts on dark surfaces and on specular materials."""
        m = self.model
        drop = np.zeros((self.h, self.w), bool)
        if albedo is not None and m.dark_albedo > 0 and m.dark_dropout_prob > 0:
            drop |= (np.asarray(albedo) < m.dark_albedo) & self.patches(m.dark_dropout_prob)
        if specular is not None and m.specular_dropout_prob > 0:
            drop |= np.asarray(specular, bool) & self.patches(m.specular_dropout_prob)
        return drop

    def flying(self, zq: np.ndarray, edge: np.ndarray, disp: np.ndarray, prob: float) -> np.ndarray:
        """Depth with flying pixels: edge pixels that read between the near and far surface."""
        k = np.ones((3, 3), np.uint8)
        lo, hi = cv2.erode(disp, k), cv2.dilate(disp, k)
        mid = np.float32(self.model.focal_px * self.model.baseline_m) / np.maximum(
            np.float32(0.5) * (lo + hi), np.float32(1e-3)
        )
        fly = edge & (self._u < np.float32(prob)) & (lo > 0)
        return np.where(fly, mid, zq)


def _despeckle(drop: np.ndarray, miss: np.ndarray) -> np.ndarray:
    """The resampled hole mask without lone pixels: a reading none of whose 8 neighbours reads
    becomes a hole, a hole all of whose 8 neighbours read becomes a reading (unless nothing was
    hit there). The sensor's correlation window makes no such lone pixels; thin shadows (lines
    of holes) are kept."""
    k = np.ones((3, 3), np.float32)
    k[1, 1] = 0.0
    n_drop = cv2.filter2D(drop.view(np.uint8), cv2.CV_8U, k, borderType=cv2.BORDER_REPLICATE)
    out = drop | (n_drop == 8)
    out &= ~(drop & (n_drop == 0))
    return out | miss


@lru_cache(maxsize=4)
def _gaussian_table() -> np.ndarray:
    """(65536,) float32 standard-normal quantiles at probabilities (k + 0.5) / 65536."""
    from scipy.special import ndtri

    p = (np.arange(65536, dtype=np.float64) + 0.5) / 65536.0
    q = ndtri(p)
    return (q / q.std()).astype(np.float32)  # unit variance exactly


@lru_cache(maxsize=16)
def _lateral_table(sigma_px: float, max_px: int, padded_width: int) -> np.ndarray:
    cuts = [
        0.5 * (1.0 + math.erf((k + 0.5) / (sigma_px * math.sqrt(2.0))))
        for k in range(-max_px, max_px)
    ]
    byte = np.arange(256)
    off = np.full(256, -max_px, np.int64)  # offset for each byte value
    for c in cuts:
        off += (byte + 0.5) / 256.0 > c
    hi, lo = np.divmod(np.arange(65536), 256)
    return (off[hi] * padded_width + off[lo]).astype(np.int32)


@lru_cache(maxsize=16)
def _padded_base(h: int, w: int, m: int) -> np.ndarray:
    wp = w + 2 * m
    base = (np.arange(h, dtype=np.int32)[:, None] + m) * wp + (np.arange(w, dtype=np.int32) + m)
    base.setflags(write=False)
    return base


@dataclass(frozen=True)
class ColorEffects:
    """Photometric changes of the colour image (the thesis's robustness experiments).

    Attributes:
        illumination_beta: in [-1, 1]; positive brightens, negative darkens, through a gamma
            curve out = in^(3^-beta) (both directions reduce contrast at one end).
        blur_sigma_px: std of a Gaussian blur, pixels (0 = none).
        noise_sigma_dn: std of additive Gaussian sensor noise, 8-bit digital numbers.
    """

    illumination_beta: float = 0.0
    blur_sigma_px: float = 0.0
    noise_sigma_dn: float = 2.0

    def __post_init__(self) -> None:
        if not -1.0 <= self.illumination_beta <= 1.0:
            raise ValueError(f"illumination_beta={self.illumination_beta}: expected -1..1")
        if self.blur_sigma_px < 0 or self.noise_sigma_dn < 0:
            raise ValueError("blur_sigma_px and noise_sigma_dn must be >= 0")

    def apply(self, bgr: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Apply illumination, blur and noise.

        Args:
            bgr: (H, W, 3) uint8 image.
            rng: random generator for the sensor noise.

        Returns:
            (H, W, 3) uint8 image (a new array).
        """
        out = bgr
        if self.illumination_beta != 0.0:
            gamma = 3.0 ** (-self.illumination_beta)
            lut = np.clip(255.0 * (np.arange(256) / 255.0) ** gamma + 0.5, 0, 255).astype(np.uint8)
            out = cv2.LUT(out, lut)
        if self.blur_sigma_px > 0:
            out = cv2.GaussianBlur(out, (0, 0), self.blur_sigma_px)
        if self.noise_sigma_dn > 0:
            n = rng.standard_normal(out.shape, dtype=np.float32) * np.float32(self.noise_sigma_dn)
            out = np.clip(out.astype(np.float32) + n, 0, 255).astype(np.uint8)
        return np.array(out, copy=True) if out is bgr else out
