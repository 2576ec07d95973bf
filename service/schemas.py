"""Request and response bodies of the HTTP API (the wire contract: extend, never rename).

Units are in the names where they are not the defaults (metres, radians, seconds, map frame).
Non-finite numbers are refused everywhere.
"""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from sbev.camera import StereoRig

_IN = ConfigDict(extra="forbid", allow_inf_nan=False, frozen=True)


class Pose(BaseModel):
    model_config = _IN
    x: float
    y: float
    theta: float


class GnssFix(BaseModel):
    model_config = _IN
    x_m: float
    y_m: float
    sigma_m: float = Field(gt=0.0, le=1000.0)


class InitialPose(BaseModel):
    model_config = _IN
    pose: Pose
    sigma_xy_m: float = Field(2.0, gt=0.0, le=10000.0)
    sigma_theta_rad: float = Field(0.2, gt=0.0, le=10.0)


class SessionCreate(BaseModel):
    model_config = _IN
    vehicle_id: str = Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9_.:\-]+$")
    calibration: StereoRig | None = Field(None, description="the stereo rig at the resolution sent; for stereo frames")
    initial_pose: InitialPose | None = None
    initial_gnss: GnssFix | None = None


class FrameMeta(BaseModel):
    """The ``meta`` form field of a frame (JSON)."""

    model_config = _IN
    timestamp_s: float = Field(ge=0.0, le=1e11)
    # the velocities measured at this frame: they carry the session's filter on to the next frame
    speed_mps: float = Field(0.0, ge=-100.0, le=100.0)
    yaw_rate_radps: float = Field(0.0, ge=-10.0, le=10.0)
    gnss: GnssFix | None = None


class LocalizeMeta(BaseModel):
    """The ``meta`` form field of a stateless ``/v1/localize`` (JSON); stereo needs the rig."""

    model_config = _IN
    calibration: StereoRig | None = None


class MeasurementOut(BaseModel):
    pose: Pose
    node: int
    distance: float | None = Field(
        description="squared L2 embedding distance to the nearest map row of the node matched; null for a "
        "direct measurement (it was not retrieved)"
    )
    accepted: bool
    direct: bool = Field(
        False,
        description="registered straight against the keyframes near the session's prediction (a confident "
        "filter), without the embedding search",
    )


class FrameOut(BaseModel):
    session_id: str | None
    timestamp_s: float | None
    pose: Pose | None = Field(description="filtered pose (None until the filter has started)")
    covariance: list[list[float]] | None
    node: int | None = Field(description="the topological node the S-BEV matched")
    measurement: MeasurementOut | None = Field(description="the raw S-BEV measurement, before the filter")
    gated: bool = Field(description="the measurement was gated out by the filter")
    map_version: int
    timings_ms: dict[str, float]


class SessionOut(BaseModel):
    session_id: str
    vehicle_id: str
    map_version: int
    frames: int
    gated: int
    created_s: float
    last_timestamp_s: float | None
    pose: Pose | None
    covariance: list[list[float]] | None


class MapVersion(BaseModel):
    version: int
    map_id: str
    bundle_map_version: int
    nodes: int
    source: str
    sha256: str | None
    added_utc: str
    active: bool = False


class ErrorDetail(BaseModel):
    code: str
    message: str


class ErrorOut(BaseModel):
    error: ErrorDetail
