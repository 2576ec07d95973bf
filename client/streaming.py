"""The gRPC client: one bidirectional ``Localize`` stream per session, frames in, estimates out."""

from __future__ import annotations

import queue
from collections.abc import Iterator

import grpc

from client.results import ClientError, Closing, Estimate, Frame, SessionInfo, error_for
from sbev.camera import StereoRig
from sbev.wire import messages, method_path

_END = object()


def _error(exc: grpc.RpcError) -> ClientError:
    code = exc.code().name if exc.code() else "UNKNOWN"
    details = exc.details() or ""
    server_code, _, message = details.partition(": ")
    return error_for(code, server_code if message else code.lower(), message or details)


def frame_message(session_id: str, frame: Frame):
    m = messages()
    msg = m.Frame(
        session_id=session_id,
        timestamp_s=frame.timestamp_s,
        speed_mps=frame.speed_mps,
        yaw_rate_radps=frame.yaw_rate_radps,
    )
    if frame.gnss_xy_m is not None:
        msg.gnss.CopyFrom(m.GnssFix(x_m=frame.gnss_xy_m[0], y_m=frame.gnss_xy_m[1], sigma_m=frame.gnss_sigma_m))
    parts = frame.encoded()
    if "sbev" in parts:
        msg.sbev_png = parts["sbev"]
    elif "left" in parts or "right" in parts:
        msg.stereo.CopyFrom(m.StereoPair(left=parts.get("left", b""), right=parts.get("right", b"")))
    return msg


class FrameStream:
    """An open ``Localize`` stream: :meth:`send` a frame, :meth:`recv` its estimate (in order)."""

    def __init__(self, channel: grpc.Channel, metadata, session_id: str):
        m = messages()
        call = channel.stream_stream(
            method_path("Localize"),
            request_serializer=m.Frame.SerializeToString,
            response_deserializer=m.PoseEstimate.FromString,
        )
        self.session_id = session_id
        self._out: queue.Queue = queue.Queue()
        self._responses = call(self._requests(), metadata=metadata)

    def _requests(self) -> Iterator:
        while (item := self._out.get()) is not _END:
            yield item

    def send(self, frame: Frame) -> None:
        self._out.put(frame_message(self.session_id, frame))

    def recv(self) -> Estimate:
        try:
            return Estimate.from_message(next(self._responses))
        except grpc.RpcError as exc:
            raise _error(exc) from None
        except StopIteration:
            raise ClientError("CANCELLED", "stream_ended", "the server closed the stream") from None

    def localize(self, frame: Frame) -> Estimate:
        self.send(frame)
        return self.recv()

    def close(self) -> None:
        self._out.put(_END)
        try:
            for _ in self._responses:
                pass
        except grpc.RpcError:
            pass


class StreamingClient(Closing):
    """``with StreamingClient("host:50051") as c: s = c.create_session("robot"); st = c.stream(s.session_id)``"""

    def __init__(self, target: str, api_key: str | None = None, timeout_s: float = 30.0):
        self._channel = grpc.insecure_channel(target, options=[("grpc.max_receive_message_length", 16 << 20)])
        self._metadata = (("x-api-key", api_key),) if api_key else ()
        self.timeout_s = timeout_s

    def close(self) -> None:
        self._channel.close()

    def _unary(self, name: str, request, response_cls):
        call = self._channel.unary_unary(
            method_path(name),
            request_serializer=type(request).SerializeToString,
            response_deserializer=response_cls.FromString,
        )
        try:
            return call(request, metadata=self._metadata, timeout=self.timeout_s)
        except grpc.RpcError as exc:
            raise _error(exc) from None

    def create_session(
        self,
        vehicle_id: str,
        calibration: StereoRig | None = None,
        initial_pose: tuple[float, float, float] | None = None,
        initial_gnss: tuple[float, float, float] | None = None,
    ) -> SessionInfo:
        m = messages()
        req = m.CreateSessionRequest(vehicle_id=vehicle_id)
        if calibration is not None:
            mount = m.CameraMount(**calibration.mount.model_dump())
            fields = calibration.model_dump(exclude={"mount"})
            req.calibration.CopyFrom(m.StereoCalibration(**fields, mount=mount))
        if initial_pose is not None:
            x, y, th = map(float, initial_pose)
            req.initial_pose.CopyFrom(m.InitialPose(pose=m.Pose2(x=x, y=y, theta=th)))
        if initial_gnss is not None:
            x, y, s = map(float, initial_gnss)
            req.initial_gnss.CopyFrom(m.GnssFix(x_m=x, y_m=y, sigma_m=s))
        info = self._unary("CreateSession", req, m.SessionInfo)
        return SessionInfo(info.session_id, info.vehicle_id, info.map_version, info.frames)

    def close_session(self, session_id: str) -> None:
        m = messages()
        self._unary("CloseSession", m.CloseSessionRequest(session_id=session_id), m.CloseSessionResponse)

    def stream(self, session_id: str) -> FrameStream:
        return FrameStream(self._channel, self._metadata, session_id)
