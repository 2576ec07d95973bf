"""The gRPC API (``proto/sbev/v1/localization.proto``) on grpc.aio, sharing the HTTP side's engine.

Servicer methods keep the proto names; the conversions between messages and the engine's plain
values are pure functions beside it. Health (``grpc.health.v1``) and reflection are served too.
"""

from __future__ import annotations

import logging
import time

import grpc
from google.protobuf.json_format import MessageToDict
from pydantic import ValidationError

from sbev.camera import StereoRig
from sbev.errors import SbevError, validation_message
from sbev.wire import SERVICE_NAME, messages
from service.engine import Engine, FrameInput
from service.errors import Invalid, ServiceError
from service.schemas import FrameMeta, FrameOut, GnssFix, InitialPose, Pose, SessionCreate

log = logging.getLogger("sbev.grpc")

_STATUS = {
    400: grpc.StatusCode.INVALID_ARGUMENT,
    401: grpc.StatusCode.UNAUTHENTICATED,
    404: grpc.StatusCode.NOT_FOUND,
    409: grpc.StatusCode.FAILED_PRECONDITION,
    413: grpc.StatusCode.RESOURCE_EXHAUSTED,
    415: grpc.StatusCode.INVALID_ARGUMENT,
    422: grpc.StatusCode.INVALID_ARGUMENT,
    429: grpc.StatusCode.RESOURCE_EXHAUSTED,
    503: grpc.StatusCode.UNAVAILABLE,
}


def status_of(exc: Exception) -> tuple[grpc.StatusCode, str]:
    if isinstance(exc, ServiceError):
        return _STATUS.get(exc.status, grpc.StatusCode.INTERNAL), f"{exc.code}: {exc.message}"
    if isinstance(exc, SbevError):
        return grpc.StatusCode.INVALID_ARGUMENT, f"invalid_input: {exc}"
    if isinstance(exc, ValidationError):
        return grpc.StatusCode.INVALID_ARGUMENT, f"invalid_input: {validation_message(exc, '')}"
    return grpc.StatusCode.INTERNAL, f"internal: {type(exc).__name__}"


# -- messages <-> engine values ---------------------------------------------------------------
def _gnss(msg) -> GnssFix:
    return GnssFix(x_m=msg.x_m, y_m=msg.y_m, sigma_m=msg.sigma_m)


def session_create_of(req) -> SessionCreate:
    fields: dict = {"vehicle_id": req.vehicle_id}
    if req.HasField("calibration"):
        fields["calibration"] = StereoRig.model_validate(
            MessageToDict(req.calibration, preserving_proto_field_name=True, always_print_fields_with_no_presence=True)
        )
    if req.HasField("initial_pose"):
        p = req.initial_pose
        fields["initial_pose"] = InitialPose(
            pose=Pose(x=p.pose.x, y=p.pose.y, theta=p.pose.theta),
            **{k: v for k, v in (("sigma_xy_m", p.sigma_xy_m), ("sigma_theta_rad", p.sigma_theta_rad)) if v},
        )
    if req.HasField("initial_gnss"):
        fields["initial_gnss"] = _gnss(req.initial_gnss)
    return SessionCreate(**fields)


def frame_of(msg) -> FrameInput:
    meta = FrameMeta(
        timestamp_s=msg.timestamp_s,
        speed_mps=msg.speed_mps,
        yaw_rate_radps=msg.yaw_rate_radps,
        gnss=_gnss(msg.gnss) if msg.HasField("gnss") else None,
    )
    kind = msg.WhichOneof("image")
    if kind == "sbev_png":
        return FrameInput(meta=meta, sbev=msg.sbev_png)
    if kind == "stereo":
        return FrameInput(meta=meta, left=msg.stereo.left or None, right=msg.stereo.right or None)
    return FrameInput(meta=meta)


def _pose_msg(pose: Pose):
    return messages().Pose2(x=pose.x, y=pose.y, theta=pose.theta)


def estimate_of(out: FrameOut):
    m = messages()
    est = m.PoseEstimate(
        session_id=out.session_id or "",
        timestamp_s=out.timestamp_s or 0.0,
        node=-1 if out.node is None else out.node,
        gated=out.gated,
        map_version=out.map_version,
    )
    if out.pose is not None:
        est.pose.CopyFrom(_pose_msg(out.pose))
        est.covariance.extend(v for row in out.covariance for v in row)
    if out.measurement is not None:
        mm = out.measurement
        est.measurement.CopyFrom(
            m.Measurement(
                pose=_pose_msg(mm.pose),
                node=mm.node,
                distance=float("nan") if mm.distance is None else mm.distance,
                accepted=mm.accepted,
                direct=mm.direct,
            )
        )
    for k, v in out.timings_ms.items():
        est.timings_ms[k] = v
    return est


def _api_key(context) -> str | None:
    for key, value in context.invocation_metadata() or ():
        if key == "x-api-key":
            return value
    return None


class LocalizationServicer:
    def __init__(self, engine: Engine):
        self.engine = engine

    async def _fail(self, context, exc: Exception):
        code, message = status_of(exc)
        if code == grpc.StatusCode.INTERNAL:
            log.error("unexpected error", exc_info=exc)
        self.engine.metrics.errors.labels(message.split(":", 1)[0]).inc()
        await context.abort(code, message)

    async def CreateSession(self, request, context):
        t = time.perf_counter()
        try:
            out = await self.engine.run(self.engine.create_session, session_create_of(request), _api_key(context))
        except (ServiceError, SbevError, ValidationError) as exc:
            await self._fail(context, exc)
        self._observe("CreateSession", t)
        return messages().SessionInfo(
            session_id=out.session_id, vehicle_id=out.vehicle_id, map_version=out.map_version, frames=out.frames
        )

    async def Localize(self, request_iterator, context):
        key = _api_key(context)
        async for msg in request_iterator:
            t = time.perf_counter()
            try:
                if not msg.session_id:
                    raise Invalid("frame.session_id is empty")
                out = await self.engine.run(self.engine.process_frame, msg.session_id, key, frame_of(msg), "grpc")
            except (ServiceError, SbevError, ValidationError) as exc:
                await self._fail(context, exc)
            self._observe("Localize", t)
            yield estimate_of(out)

    async def CloseSession(self, request, context):
        try:
            await self.engine.run(self.engine.close_session, request.session_id, _api_key(context))
        except (ServiceError, SbevError) as exc:
            await self._fail(context, exc)
        return messages().CloseSessionResponse(closed=True)

    def _observe(self, method: str, t0: float) -> None:
        self.engine.metrics.request_seconds.labels("grpc", method).observe(time.perf_counter() - t0)


def add_to_server(servicer: LocalizationServicer, server) -> None:
    m = messages()
    handlers = {
        "CreateSession": grpc.unary_unary_rpc_method_handler(
            servicer.CreateSession, m.CreateSessionRequest.FromString, m.SessionInfo.SerializeToString
        ),
        "Localize": grpc.stream_stream_rpc_method_handler(
            servicer.Localize, m.Frame.FromString, m.PoseEstimate.SerializeToString
        ),
        "CloseSession": grpc.unary_unary_rpc_method_handler(
            servicer.CloseSession, m.CloseSessionRequest.FromString, m.CloseSessionResponse.SerializeToString
        ),
    }
    server.add_generic_rpc_handlers((grpc.method_handlers_generic_handler(SERVICE_NAME, handlers),))


def build_server(engine: Engine, address: str):
    """(server, health servicer, bound port) of a grpc.aio server, not yet started."""
    from grpc_health.v1 import health, health_pb2, health_pb2_grpc
    from grpc_reflection.v1alpha import reflection, reflection_pb2

    limit = engine.settings.max_body_bytes
    server = grpc.aio.server(
        options=[("grpc.max_receive_message_length", limit), ("grpc.max_send_message_length", 4 << 20)]
    )
    add_to_server(LocalizationServicer(engine), server)
    health_servicer = health.aio.HealthServicer()
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    pool = messages().pool
    for desc in (health_pb2.DESCRIPTOR, reflection_pb2.DESCRIPTOR):
        try:  # so reflection can describe these services too
            pool.FindFileByName(desc.name)
        except KeyError:
            pool.AddSerializedFile(desc.serialized_pb)
    names = (SERVICE_NAME, health.SERVICE_NAME, reflection.SERVICE_NAME)
    reflection.enable_server_reflection(names, server, pool=pool)
    port = server.add_insecure_port(address)
    if port == 0:
        raise Invalid(f"cannot listen for gRPC on {address}")
    return server, health_servicer, port
