"""What photos say about themselves: EXIF and XMP (DJI's ``drone-dji`` tags) read with Pillow.

:func:`read_photo` decodes the whole image (a truncated or corrupt file is found here, with its name,
not inside SfM) and returns its :class:`Photo`: size, orientation tag, GPS latitude, longitude and
altitude, DJI's absolute/relative altitude and gimbal angles, and the focal length (mm and 35 mm
equivalent) that is the intrinsics prior.
"""

from __future__ import annotations

import dataclasses
import math
import pathlib

from gsrecon.core.errors import InputDataError

_GPS_IFD, _EXIF_IFD = 0x8825, 0x8769
_DJI_KEYS = {"AbsoluteAltitude": "abs_alt_m", "RelativeAltitude": "rel_alt_m", "GimbalYawDegree": "gimbal_yaw_deg",
             "GimbalPitchDegree": "gimbal_pitch_deg", "GimbalRollDegree": "gimbal_roll_deg",
             "GpsLatitude": "xmp_lat_deg", "GpsLongitude": "xmp_lon_deg", "GpsLongtitude": "xmp_lon_deg"}


@dataclasses.dataclass(frozen=True)
class Photo:
    name: str
    width: int
    height: int
    orientation: int = 1                    # EXIF orientation tag (1: pixels as stored)
    make: str | None = None
    model: str | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_m: float | None = None              # EXIF GPS altitude (or DJI's absolute altitude without it)
    rel_alt_m: float | None = None          # DJI: above the take-off point
    gimbal_yaw_deg: float | None = None
    gimbal_pitch_deg: float | None = None   # -90: looking straight down
    gimbal_roll_deg: float | None = None
    focal_mm: float | None = None
    focal_35mm: float | None = None

    @property
    def has_gps(self) -> bool:
        return self.lat_deg is not None and self.lon_deg is not None and self.alt_m is not None

    def focal_px(self) -> float | None:
        """The focal length in pixels from the 35 mm equivalent (36 mm across the long side), if known."""
        if not self.focal_35mm:
            return None
        return self.focal_35mm / 36.0 * max(self.width, self.height)

    def to_json(self) -> dict:
        return {k: v for k, v in dataclasses.asdict(self).items() if v is not None}


def _number(value) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return v if math.isfinite(v) else None


def _degrees(dms, ref) -> float | None:
    try:
        d, m, s = (float(x) for x in dms)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    value = d + m / 60.0 + s / 3600.0
    ref = ref.decode(errors="ignore") if isinstance(ref, bytes) else (ref or "")
    return -value if ref.strip().upper() in ("S", "W") else value


def _text(value) -> str | None:
    if value is None:
        return None
    if isinstance(value, bytes):
        value = value.decode(errors="ignore")
    value = str(value).strip("\x00 ").strip()
    return value or None


def _walk(node, found: dict) -> None:
    """Collect the DJI keys anywhere in Pillow's XMP dictionary (namespaces are stripped)."""
    if isinstance(node, dict):
        for k, v in node.items():
            if k in _DJI_KEYS and not isinstance(v, (dict, list)):
                found.setdefault(_DJI_KEYS[k], _number(v))
            else:
                _walk(v, found)
    elif isinstance(node, list):
        for v in node:
            _walk(v, found)


def read_photo(path) -> Photo:
    """The :class:`Photo` of ``path``; :class:`InputDataError` naming the file if it is not a whole image."""
    from PIL import Image, UnidentifiedImageError

    path = pathlib.Path(path)
    try:
        with Image.open(path) as im:
            im.load()                      # decode everything: truncation and corruption show here
            exif = im.getexif()
            try:
                xmp = im.getxmp()
            except Exception:              # XMP is optional metadata: unreadable XMP is no XMP
                xmp = {}
            width, height = im.size
    except FileNotFoundError:
        raise InputDataError(f"{path}: file not found") from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise InputDataError(f"{path}: not a readable image ({e})") from None
    gps = exif.get_ifd(_GPS_IFD)
    sub = exif.get_ifd(_EXIF_IFD)
    dji: dict = {}
    _walk(xmp, dji)
    lat = _degrees(gps.get(2), gps.get(1)) if 2 in gps else dji.get("xmp_lat_deg")
    lon = _degrees(gps.get(4), gps.get(3)) if 4 in gps else dji.get("xmp_lon_deg")
    alt = _number(gps.get(6))
    if alt is not None and gps.get(5) in (1, b"\x01"):
        alt = -alt                         # GPSAltitudeRef 1: below sea level
    if alt is None:
        alt = dji.get("abs_alt_m")
    return Photo(name=path.name, width=width, height=height, orientation=int(exif.get(0x0112, 1) or 1),
                 make=_text(exif.get(0x010F)), model=_text(exif.get(0x0110)), lat_deg=lat, lon_deg=lon, alt_m=alt,
                 rel_alt_m=dji.get("rel_alt_m"), gimbal_yaw_deg=dji.get("gimbal_yaw_deg"),
                 gimbal_pitch_deg=dji.get("gimbal_pitch_deg"), gimbal_roll_deg=dji.get("gimbal_roll_deg"),
                 focal_mm=_number(sub.get(0x920A)), focal_35mm=_number(sub.get(0xA405)) or None)
