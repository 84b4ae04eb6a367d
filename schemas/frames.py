"""RgbdFrame: one color image and its registered depth image, in lock-step, with intrinsics."""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from pydantic import ConfigDict, Field, PrivateAttr, model_validator

from . import framecodec
from .base import WireModel

MAX_SIDE_PX = 4096


class CameraIntrinsics(WireModel):
    """Pinhole intrinsics of the (registered) color/depth camera."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    fx: float = Field(gt=0, description="Focal length along x, pixels.")
    fy: float = Field(gt=0, description="Focal length along y, pixels.")
    cx: float = Field(description="Principal point x, pixels.")
    cy: float = Field(description="Principal point y, pixels.")
    width: int = Field(gt=0, le=MAX_SIDE_PX, description="Image width, pixels.")
    height: int = Field(gt=0, le=MAX_SIDE_PX, description="Image height, pixels.")
    depth_scale: float = Field(
        default=1000.0, gt=0, description="Depth units per metre (1000 = millimetres)."
    )

    @classmethod
    def kinect_v1(cls, width: int = 640, height: int = 480) -> CameraIntrinsics:
        """Kinect v1 / Xtion geometry (fx = fy = 525 px at 640x480), scaled to the size."""
        s = width / 640.0
        return cls(
            fx=525.0 * s,
            fy=525.0 * s,
            cx=(width - 1) / 2.0,
            cy=(height - 1) / 2.0,
            width=width,
            height=height,
            depth_scale=1000.0,
        )

    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix K."""
        return np.array(
            [[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]], dtype=np.float64
        )


class CameraMount(WireModel):
    """Where the camera sits on the chair: the camera-to-base transform.

    Base frame (REP 103): origin on the floor under the chair's rotation centre, +x forward,
    +y left, +z up. Camera optical frame: +x right, +y down, +z forward.
    """

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    height_m: float = Field(default=1.0, ge=0, le=5, description="Optical centre above floor, m.")
    tilt_deg: float = Field(
        default=10.0, ge=-89, le=89, description="Downward pitch of the optical axis, degrees."
    )
    x_m: float = Field(default=0.0, description="Optical centre ahead of the base origin, m.")
    y_m: float = Field(default=0.0, description="Optical centre left of the base origin, m.")

    def camera_to_base(self) -> np.ndarray:
        """4x4 homogeneous transform taking camera-frame points to the base frame."""
        t = math.radians(self.tilt_deg)
        c, s = math.cos(t), math.sin(t)
        # Columns: camera x (right), y (down), z (forward) expressed in base axes, with the
        # forward axis pitched down by `tilt`.
        r = np.array(
            [
                [0.0, -s, c],
                [-1.0, 0.0, 0.0],
                [0.0, -c, -s],
            ]
        )
        m = np.eye(4)
        m[:3, :3] = r
        m[:3, 3] = [self.x_m, self.y_m, self.height_m]
        return m


def _check_header(field: str, check: Any, data: bytes, shape: tuple[int, int]) -> None:
    try:
        check(data, shape)
    except framecodec.CodecError as exc:
        raise ValueError(f"{field}: {exc}") from None


class _DecodedCache(dict[str, tuple[bytes, np.ndarray]]):
    """Decoded images of a frame: never part of its equality (pydantic compares private
    attributes), so a frame that was looked at equals the same frame fresh from the wire."""

    def __eq__(self, other: object) -> bool:
        return isinstance(other, _DecodedCache)

    __hash__ = None


ColorEncoding = Literal["bgr8", "jpeg"]
DepthEncoding = Literal["raw", "rvl", "png"]


class RgbdFrame(WireModel):
    """One synchronized color + depth pair, depth registered to color (1:1 pixels)."""

    robot: str = Field(default="jiaolong", min_length=1, max_length=64, description="Robot id.")
    frame_id: str = Field(default="camera_optical", max_length=64, description="Sensor frame.")
    seq: int = Field(ge=0, description="Frame sequence number from the capture process.")
    stamp_ns: int = Field(ge=0, description="Capture time, UNIX epoch, nanoseconds.")
    intrinsics: CameraIntrinsics = Field(description="Intrinsics of the registered pair.")
    color_encoding: ColorEncoding = Field(
        default="bgr8",
        description="How `color` is coded: bgr8 (raw pixels) or jpeg (a JPEG of the BGR image).",
    )
    color_shape: tuple[int, int, int] = Field(description="Color array shape (height, width, 3).")
    color: bytes = Field(
        description="Color: bgr8, row-major, height*width*3 bytes; or the JPEG file's bytes."
    )
    depth_encoding: DepthEncoding = Field(
        default="raw",
        description=(
            "How `depth` is coded: raw (uint16 pixels), rvl (run-length + variable-length "
            "differences, lossless; layout in schemas/framecodec.py) or png (16-bit grey PNG). "
            "Absent in version-1 payloads: raw."
        ),
    )
    depth_shape: tuple[int, int] = Field(description="Depth array shape (height, width).")
    depth: bytes = Field(
        description=(
            "Depth in 1/depth_scale m, 0 = no reading: raw, little-endian uint16, row-major; "
            "or the rvl / png payload."
        )
    )
    mount: CameraMount | None = Field(
        default=None, description="Camera-to-base transform, when known."
    )
    # Decoded images, keyed by the bytes object they came from (a model_copy shares this dict).
    _decoded: _DecodedCache = PrivateAttr(default_factory=lambda: _DecodedCache())

    @model_validator(mode="after")
    def _sizes(self) -> RgbdFrame:
        h, w, ch = self.color_shape
        if ch != 3:
            raise ValueError(f"color_shape: expected 3 channels for bgr8, got {ch}")
        if (h, w) != (self.intrinsics.height, self.intrinsics.width):
            raise ValueError(
                f"color_shape: {h}x{w} does not match intrinsics "
                f"{self.intrinsics.height}x{self.intrinsics.width}"
            )
        if tuple(self.depth_shape) != (h, w):
            raise ValueError(f"depth_shape: {self.depth_shape} does not match color {h}x{w}")
        # Compressed images: their headers must give this size (the pixel cap, before any
        # decoding); the pixels are checked when decoded (color_array / depth_array).
        if self.color_encoding == "jpeg":
            _check_header("color", framecodec.check_jpeg, self.color, (h, w))
        elif len(self.color) != h * w * 3:
            raise ValueError(f"color: expected {h * w * 3} bytes, got {len(self.color)}")
        if self.depth_encoding == "png":
            _check_header("depth", framecodec.check_png, self.depth, (h, w))
        elif self.depth_encoding == "rvl":
            if len(self.depth) < framecodec.RVL_HEAD.size:
                raise ValueError(f"depth: {len(self.depth)} bytes, shorter than the rvl header")
        elif len(self.depth) != h * w * 2:
            raise ValueError(f"depth: expected {h * w * 2} bytes, got {len(self.depth)}")
        return self

    @classmethod
    def from_arrays(
        cls,
        color: np.ndarray,
        depth: np.ndarray,
        intrinsics: CameraIntrinsics,
        *,
        seq: int,
        stamp_ns: int,
        robot: str = "jiaolong",
        frame_id: str = "camera_optical",
        mount: CameraMount | None = None,
    ) -> RgbdFrame:
        """Build a frame from a (H, W, 3) uint8 BGR image and a (H, W) uint16 depth image."""
        if color.dtype != np.uint8 or color.ndim != 3:
            raise ValueError(f"color: expected (H, W, 3) uint8, got {color.shape} {color.dtype}")
        if depth.dtype != np.uint16 or depth.ndim != 2:
            raise ValueError(f"depth: expected (H, W) uint16, got {depth.shape} {depth.dtype}")
        return cls(
            robot=robot,
            frame_id=frame_id,
            seq=seq,
            stamp_ns=stamp_ns,
            intrinsics=intrinsics,
            color_shape=(int(color.shape[0]), int(color.shape[1]), int(color.shape[2])),
            color=np.ascontiguousarray(color).tobytes(),
            depth_shape=(int(depth.shape[0]), int(depth.shape[1])),
            depth=np.ascontiguousarray(depth, dtype="<u2").tobytes(),
            mount=mount,
        )

    def _cached(self, name: str, data: bytes, decode: Any, shape: tuple[int, ...]) -> np.ndarray:
        hit = self._decoded.get(name)
        if hit is not None and hit[0] is data:
            return hit[1]
        try:
            arr = decode(data, shape)
        except framecodec.CodecError as exc:
            from .wire import WireError  # wire imports this module

            raise WireError(name, str(exc), "RgbdFrame") from None
        arr.flags.writeable = False
        self._decoded[name] = (data, arr)
        return arr

    def color_array(self) -> np.ndarray:
        """The color image as a read-only (H, W, 3) uint8 BGR array.

        bgr8: a view of ``color`` (no copy). jpeg: decoded once, then cached.

        Raises:
            WireError: (field ``color``) a JPEG that does not decode to ``color_shape``.
        """
        if self.color_encoding == "bgr8":
            return np.frombuffer(self.color, dtype=np.uint8).reshape(self.color_shape)
        return self._cached("color", self.color, framecodec.jpeg_decode, self.color_shape)

    def depth_array(self) -> np.ndarray:
        """The depth as a read-only (H, W) uint16 array; 0 = no reading.

        raw: a view of ``depth`` (no copy). rvl, png: decoded once, then cached.

        Raises:
            WireError: (field ``depth``) a payload that does not decode to ``depth_shape``.
        """
        if self.depth_encoding == "raw":
            return np.frombuffer(self.depth, dtype="<u2").reshape(self.depth_shape)
        decode = framecodec.rvl_decode if self.depth_encoding == "rvl" else framecodec.png_decode
        return self._cached("depth", self.depth, decode, self.depth_shape)

    @property
    def compressed(self) -> bool:
        """True when either image is coded (not raw pixels)."""
        return self.color_encoding != "bgr8" or self.depth_encoding != "raw"

    def encoded(
        self,
        depth_encoding: DepthEncoding = "raw",
        color_encoding: ColorEncoding = "bgr8",
        *,
        jpeg_quality: int = framecodec.DEFAULT_JPEG_QUALITY,
        png_level: int = framecodec.DEFAULT_PNG_LEVEL,
    ) -> RgbdFrame:
        """This frame with its images coded as asked (``self`` when nothing changes).

        Args:
            depth_encoding: raw, rvl or png (all lossless).
            color_encoding: bgr8 or jpeg (lossy).
            jpeg_quality: 1..100, for jpeg.
            png_level: zlib level 0..9, for png.
        """
        update: dict[str, Any] = {}
        if depth_encoding != self.depth_encoding:
            depth = self.depth_array()
            if depth_encoding == "raw":
                data = np.ascontiguousarray(depth, dtype="<u2").tobytes()
            elif depth_encoding == "rvl":
                data = framecodec.rvl_encode(depth)
            else:
                data = framecodec.png_encode(depth, png_level)
            update.update(depth=data, depth_encoding=depth_encoding)
        if color_encoding != self.color_encoding:
            color = self.color_array()
            if color_encoding == "bgr8":
                data = np.ascontiguousarray(color).tobytes()
            else:
                data = framecodec.jpeg_encode(color, jpeg_quality)
            update.update(color=data, color_encoding=color_encoding)
        if not update:
            return self
        # Validated again (headers against shapes); the decoded cache starts empty.
        return type(self).model_validate({**self.__dict__, **update})

    def decoded(self) -> RgbdFrame:
        """This frame with raw images (``self`` when already raw): for code that reads the bytes.

        Raises:
            WireError: a compressed image that does not decode (its field named).
        """
        return self.encoded("raw", "bgr8")

    def depth_m(self) -> np.ndarray:
        """Depth in metres as (H, W) float32; NaN where there is no reading."""
        d = self.depth_array().astype(np.float32) / np.float32(self.intrinsics.depth_scale)
        d[d == 0] = np.nan
        return d
