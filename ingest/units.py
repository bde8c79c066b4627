"""Unit conversion: the one place in ``ingest`` where source units become SI.

Every function multiplies by an exact factor, so it works alike on Python numbers, numpy
arrays and polars expressions (``ft_to_m(pl.col("Local_Y"))``). The factors are the exact
legal definitions (international foot and mile).
"""

from __future__ import annotations

from typing import TypeVar

from forensic.trace_values import NS_PER_S as _CONTRACT_NS_PER_S

#: Metres per international foot (exact).
M_PER_FT = 0.3048
#: Metres per international mile (exact: 5280 ft).
M_PER_MI = 1609.344
#: Seconds per hour.
S_PER_H = 3600.0
#: (m/s) per (mile per hour) (exact: 1609.344 / 3600).
MPS_PER_MPH = M_PER_MI / S_PER_H
#: (m/s) per (km/h).
MPS_PER_KPH = 1000.0 / S_PER_H
#: Nanoseconds per millisecond and per second (integers: timestamps stay exact).
NS_PER_MS = 1_000_000
NS_PER_S = _CONTRACT_NS_PER_S  # the trace contract's (forensic.trace_values)

T = TypeVar("T")


def ft_to_m(value: T) -> T:
    """Length: feet -> metres."""
    return value * M_PER_FT  # type: ignore[operator,return-value]


def ftps_to_mps(value: T) -> T:
    """Speed: feet per second -> metres per second."""
    return value * M_PER_FT  # type: ignore[operator,return-value]


def ftps2_to_mps2(value: T) -> T:
    """Acceleration: feet per second squared -> metres per second squared."""
    return value * M_PER_FT  # type: ignore[operator,return-value]


def mph_to_mps(value: T) -> T:
    """Speed: miles per hour -> metres per second."""
    return value * MPS_PER_MPH  # type: ignore[operator,return-value]


def mps_to_mph(value: T) -> T:
    """Speed: metres per second -> miles per hour (for human summaries)."""
    return value / MPS_PER_MPH  # type: ignore[operator,return-value]


def kph_to_mps(value: T) -> T:
    """Speed: kilometres per hour -> metres per second."""
    return value * MPS_PER_KPH  # type: ignore[operator,return-value]


def m_to_mi(value: T) -> T:
    """Length: metres -> miles (for human summaries)."""
    return value / M_PER_MI  # type: ignore[operator,return-value]


def ms_to_ns(value: T) -> T:
    """Time: integer milliseconds -> integer nanoseconds (exact for integers)."""
    return value * NS_PER_MS  # type: ignore[operator,return-value]


def s_to_ns(value: float) -> int:
    """Time: seconds (float) -> integer nanoseconds, rounded to the nearest ns."""
    return int(round(value * NS_PER_S))


def ns_to_s(value: T) -> T:
    """Time: nanoseconds -> seconds (float)."""
    return value / NS_PER_S  # type: ignore[operator,return-value]


# --- V2X message encodings (facts in docs/ingest.md, "Real V2X logs") -------------------
#
# Each raw integer field of SAE J2735 and ETSI ITS messages has a least significant bit
# (LSB) and, for most fields, one value meaning "unavailable". The decoders return None for
# that value; a None is counted as ``unavailable`` by the ingesters and never read as 0.

#: J2735 Speed: LSB 0.02 m/s, 8191 = unavailable.
J2735_SPEED_LSB_MPS = 0.02
J2735_SPEED_UNAVAILABLE = 8191
#: J2735 Acceleration (longitudinal, lateral): LSB 0.01 m/s^2, 2001 = unavailable (+-2000 saturate).
J2735_ACCEL_LSB_MPS2 = 0.01
J2735_ACCEL_UNAVAILABLE = 2001
#: J2735 VerticalAcceleration: LSB 0.02 g, -127 = unavailable.
J2735_VERT_ACCEL_UNAVAILABLE = -127
#: J2735 Latitude / Longitude: LSB 1e-7 deg; 900000001 / 1800000001 = unavailable.
J2735_LATLON_LSB_DEG = 1e-7
J2735_LAT_UNAVAILABLE = 900000001
J2735_LON_UNAVAILABLE = 1800000001
#: J2735 Elevation: LSB 0.1 m, -4096 = unavailable.
J2735_ELEV_LSB_M = 0.1
J2735_ELEV_UNAVAILABLE = -4096
#: J2735 Heading: LSB 0.0125 deg, 28800 = unavailable.
J2735_HEADING_LSB_DEG = 0.0125
J2735_HEADING_UNAVAILABLE = 28800
#: J2735 SteeringWheelAngle: LSB 1.5 deg, 127 = unavailable.
J2735_ANGLE_LSB_DEG = 1.5
J2735_ANGLE_UNAVAILABLE = 127
#: J2735 DSecond (secMark): ms within the minute, 65535 = unavailable (60000..60999 leap second).
J2735_SECMARK_UNAVAILABLE = 65535
#: J2735 VehicleLength / VehicleWidth: cm, 0 = unavailable (CARMA's constant).
J2735_SIZE_LSB_M = 0.01
J2735_SIZE_UNAVAILABLE = 0
#: CARMA YawRate: LSB 0.01 deg/s; CARMA declares 0 unavailable, J2735 has no sentinel.
J2735_YAWRATE_LSB_DEGPS = 0.01

#: ETSI CAM SpeedValue: LSB 0.01 m/s, 16383 = unavailable.
CAM_SPEED_LSB_MPS = 0.01
CAM_SPEED_UNAVAILABLE = 16383
#: ETSI CAM LongitudinalAccelerationValue / AccelerationValue: LSB 0.1 m/s^2, 161 = unavailable.
CAM_ACCEL_LSB_MPS2 = 0.1
CAM_ACCEL_UNAVAILABLE = 161
#: ETSI CAM latitude / longitude: LSB 1e-7 deg, 900000001 / 1800000001 = unavailable.
CAM_LATLON_LSB_DEG = 1e-7
CAM_LAT_UNAVAILABLE = 900000001
CAM_LON_UNAVAILABLE = 1800000001
#: ETSI CAM HeadingValue: LSB 0.1 deg, 3601 = unavailable.
CAM_HEADING_LSB_DEG = 0.1
CAM_HEADING_UNAVAILABLE = 3601
#: ETSI CAM VehicleLengthValue: LSB 0.1 m, 1023 = unavailable (1022 = out of range).
CAM_LENGTH_LSB_M = 0.1
CAM_LENGTH_UNAVAILABLE = 1023
#: ETSI generation_delta_time: TimestampIts (ms since 2004-01-01 UTC) modulo 65536.
CAM_GENERATION_DELTA_MODULO = 65536

#: CARMA MobilityOperation ECEF coordinates and LocationECEF: integer cm.
M_PER_CM = 0.01
#: WGS84 ellipsoid, for lat/lon -> local metres.
WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563


def _scaled(raw: int | None, lsb: float, unavailable: int | None, low: int, high: int) -> float | None:
    """``raw * lsb``, or None for None, the unavailable value, or a value outside ``low..high``."""
    if raw is None or raw == unavailable or not low <= raw <= high:
        return None
    return raw * lsb


def j2735_speed_mps(raw: int | None) -> float | None:
    """J2735 Speed (0..8190, LSB 0.02 m/s) -> m/s; None when unavailable (8191) or out of range."""
    return _scaled(raw, J2735_SPEED_LSB_MPS, J2735_SPEED_UNAVAILABLE, 0, 8190)


def j2735_accel_mps2(raw: int | None) -> float | None:
    """J2735 Acceleration (-2000..2000, LSB 0.01 m/s^2) -> m/s^2; None when 2001 or out of range."""
    return _scaled(raw, J2735_ACCEL_LSB_MPS2, J2735_ACCEL_UNAVAILABLE, -2000, 2000)


def j2735_lat_deg(raw: int | None) -> float | None:
    """J2735 Latitude (1e-7 deg) -> deg; None when 900000001 or out of range."""
    return _scaled(raw, J2735_LATLON_LSB_DEG, J2735_LAT_UNAVAILABLE, -900000000, 900000000)


def j2735_lon_deg(raw: int | None) -> float | None:
    """J2735 Longitude (1e-7 deg) -> deg; None when 1800000001 or out of range."""
    return _scaled(raw, J2735_LATLON_LSB_DEG, J2735_LON_UNAVAILABLE, -1799999999, 1800000000)


def j2735_heading_deg(raw: int | None) -> float | None:
    """J2735 Heading (0..28799, LSB 0.0125 deg) -> deg; None when 28800."""
    return _scaled(raw, J2735_HEADING_LSB_DEG, J2735_HEADING_UNAVAILABLE, 0, 28799)


def j2735_elev_m(raw: int | None) -> float | None:
    """J2735 Elevation (-4095..61439, LSB 0.1 m) -> m; None when -4096."""
    return _scaled(raw, J2735_ELEV_LSB_M, J2735_ELEV_UNAVAILABLE, -4095, 61439)


def j2735_length_m(raw: int | None) -> float | None:
    """J2735 VehicleLength (1..4095 cm) -> m; None when 0."""
    return _scaled(raw, J2735_SIZE_LSB_M, J2735_SIZE_UNAVAILABLE, 1, 4095)


def j2735_secmark_ms(raw: int | None) -> int | None:
    """J2735 DSecond (ms within the minute, 0..60999 with the leap second); None when 65535."""
    if raw is None or raw == J2735_SECMARK_UNAVAILABLE or not 0 <= raw <= 60999:
        return None
    return raw


def cam_speed_mps(raw: int | None) -> float | None:
    """ETSI SpeedValue (0..16382, LSB 0.01 m/s) -> m/s; None when 16383."""
    return _scaled(raw, CAM_SPEED_LSB_MPS, CAM_SPEED_UNAVAILABLE, 0, 16382)


def cam_accel_mps2(raw: int | None) -> float | None:
    """ETSI (Longitudinal)AccelerationValue (-160..160, LSB 0.1 m/s^2) -> m/s^2; None when 161."""
    return _scaled(raw, CAM_ACCEL_LSB_MPS2, CAM_ACCEL_UNAVAILABLE, -160, 160)


def cam_lat_deg(raw: int | None) -> float | None:
    """ETSI Latitude (1e-7 deg) -> deg; None when 900000001."""
    return _scaled(raw, CAM_LATLON_LSB_DEG, CAM_LAT_UNAVAILABLE, -900000000, 900000000)


def cam_lon_deg(raw: int | None) -> float | None:
    """ETSI Longitude (1e-7 deg) -> deg; None when 1800000001."""
    return _scaled(raw, CAM_LATLON_LSB_DEG, CAM_LON_UNAVAILABLE, -1800000000, 1800000000)


def cam_heading_deg(raw: int | None) -> float | None:
    """ETSI HeadingValue (0..3600, LSB 0.1 deg) -> deg; None when 3601."""
    return _scaled(raw, CAM_HEADING_LSB_DEG, CAM_HEADING_UNAVAILABLE, 0, 3600)


def cam_length_m(raw: int | None) -> float | None:
    """ETSI VehicleLengthValue (1..1021, LSB 0.1 m) -> m; None when 1022 (out of range) or 1023."""
    return _scaled(raw, CAM_LENGTH_LSB_M, CAM_LENGTH_UNAVAILABLE, 1, 1021)


def cm_to_m(value: T) -> T:
    """Length: centimetres -> metres (CARMA ECEF coordinates, J2735 vehicle size)."""
    return value * M_PER_CM  # type: ignore[operator,return-value]


def latlon_to_local_m(lat_deg: float, lon_deg: float, lat0_deg: float, lon0_deg: float) -> tuple[float, float]:
    """WGS84 lat/lon -> (east, north) metres in the tangent plane at (lat0, lon0).

    Uses the ellipsoid's meridian and prime-vertical radii of curvature at ``lat0``; over a
    few km the error against a full geodetic projection is below 1 cm per km.
    """
    import math

    e2 = WGS84_F * (2.0 - WGS84_F)
    phi = math.radians(lat0_deg)
    s = math.sin(phi)
    w = math.sqrt(1.0 - e2 * s * s)
    n_radius = WGS84_A_M / w
    m_radius = WGS84_A_M * (1.0 - e2) / (w * w * w)
    east = math.radians(lon_deg - lon0_deg) * n_radius * math.cos(phi)
    north = math.radians(lat_deg - lat0_deg) * m_radius
    return east, north


def local_m_to_latlon(east_m: float, north_m: float, lat0_deg: float, lon0_deg: float) -> tuple[float, float]:
    """Inverse of :func:`latlon_to_local_m` (for writing samples)."""
    import math

    e2 = WGS84_F * (2.0 - WGS84_F)
    phi = math.radians(lat0_deg)
    s = math.sin(phi)
    w = math.sqrt(1.0 - e2 * s * s)
    n_radius = WGS84_A_M / w
    m_radius = WGS84_A_M * (1.0 - e2) / (w * w * w)
    return lat0_deg + math.degrees(north_m / m_radius), lon0_deg + math.degrees(east_m / (n_radius * math.cos(phi)))
