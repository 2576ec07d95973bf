"""The gRPC API against a real grpc.aio server: streams, one session across both protocols,
health and reflection, status codes of refused frames."""

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from client import LocalizationClient, StreamingClient
from client.results import AuthError, ClientError, Frame, NotFoundError
from sbev.datasets import open_drive
from sbev.wire import SERVICE_NAME
from tests.servers import API_KEYS


def frames_of(drive, sbevs, n):
    speed, yaw, _ = drive.sensor_rows()
    return [Frame(float(drive.timestamps_s[i]), float(speed[i]), float(yaw[i]), sbev=sbevs[i]) for i in range(n)]


def test_stream_gives_one_estimate_per_frame_in_order(server, tiny_drive, tiny_sbevs):
    drive = open_drive(tiny_drive)
    with StreamingClient(server.grpc_target, api_key=API_KEYS[0]) as c:
        s = c.create_session("robot-1")
        stream = c.stream(s.session_id)
        frames = frames_of(drive, tiny_sbevs, 15)
        for f in frames:
            stream.send(f)  # all sent before any answer is read
        answers = [stream.recv() for _ in frames]
        stream.close()
        assert [a.timestamp_s for a in answers] == [f.timestamp_s for f in frames]
        assert all(a.map_version == 1 and a.measurement is not None for a in answers)
        assert all(np.isnan(a.measurement.distance) == a.measurement.direct for a in answers)
        err = np.linalg.norm(answers[-1].pose_map[:2] - drive.poses_map[14, :2])
        assert err < 3.0 and answers[-1].covariance.shape == (3, 3)
        c.close_session(s.session_id)
        with pytest.raises(NotFoundError):
            c.close_session(s.session_id)


def test_a_session_made_on_one_protocol_serves_the_other(server, tiny_drive, tiny_sbevs):
    drive = open_drive(tiny_drive)
    frames = frames_of(drive, tiny_sbevs, 10)
    with LocalizationClient(server.http_url, API_KEYS[0]) as h, StreamingClient(server.grpc_target, API_KEYS[0]) as g:
        ref = h.create_session("both")
        ref_poses = [h.send_frame(ref.session_id, f).pose_map for f in frames]
        mixed = g.create_session("both")
        stream = g.stream(mixed.session_id)
        poses = []
        for i, f in enumerate(frames):  # alternate: gRPC-created session, frames over both protocols
            poses.append(stream.localize(f).pose_map if i % 2 else h.send_frame(mixed.session_id, f).pose_map)
        stream.close()
        np.testing.assert_array_equal(np.array(poses), np.array(ref_poses))
        assert h.session(mixed.session_id)["frames"] == 10


def test_refused_frames_end_the_stream_with_a_status(server, tiny_sbevs):
    with StreamingClient(server.grpc_target, api_key=API_KEYS[0]) as c:
        s = c.create_session("robot-2")
        stream = c.stream(s.session_id)
        stream.localize(Frame(5.0, sbev=tiny_sbevs[0]))
        with pytest.raises(ClientError) as err:
            stream.localize(Frame(6.0, sbev=np.zeros((3, 3), np.uint8)))
        assert err.value.status == "INVALID_ARGUMENT" and "3x3" in err.value.message
        stream = c.stream(s.session_id)
        with pytest.raises(ClientError) as err:
            stream.localize(Frame(1.0, sbev=tiny_sbevs[1]))  # time going back
        assert err.value.status == "FAILED_PRECONDITION" and "goes back" in err.value.message
        stream = c.stream("no-such-session")
        with pytest.raises(NotFoundError):
            stream.localize(Frame(1.0))
    with StreamingClient(server.grpc_target) as anon:
        with pytest.raises(AuthError):
            anon.create_session("x")
    with LocalizationClient(server.http_url, API_KEYS[0]) as h:
        assert h.session(s.session_id)["frames"] == 1  # the refused frames changed nothing


def test_health_and_reflection(server):
    from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

    with grpc.insecure_channel(server.grpc_target) as ch:
        health = health_pb2_grpc.HealthStub(ch)
        for service in ("", SERVICE_NAME):
            got = health.Check(health_pb2.HealthCheckRequest(service=service), timeout=10)
            assert got.status == health_pb2.HealthCheckResponse.SERVING
        stub = reflection_pb2_grpc.ServerReflectionStub(ch)
        answers = stub.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]))
        names = {s.name for s in next(answers).list_services_response.service}
        assert SERVICE_NAME in names and "grpc.health.v1.Health" in names
        answers = stub.ServerReflectionInfo(
            iter([reflection_pb2.ServerReflectionRequest(file_containing_symbol=SERVICE_NAME)])
        )
        assert next(answers).file_descriptor_response.file_descriptor_proto


def test_health_turns_not_serving_before_shutdown_drains(tiny_bundle, tmp_path):
    import signal
    import threading

    from tests.servers import start_server

    srv = start_server(tiny_bundle, tmp_path, env={"SBEV_GRACE_S": "2"})
    seen = []
    with grpc.insecure_channel(srv.grpc_target) as ch:
        watch = health_pb2_grpc.HealthStub(ch).Watch(health_pb2.HealthCheckRequest(service=SERVICE_NAME), timeout=60)
        first = next(watch)
        assert first.status == health_pb2.HealthCheckResponse.SERVING

        def read():
            try:
                for msg in watch:
                    seen.append(msg.status)
            except grpc.RpcError:
                pass  # the server has gone: the stream ends

        reader = threading.Thread(target=read)
        reader.start()
        srv.proc.send_signal(signal.SIGINT)
        reader.join(30)
    assert srv.proc.wait(30) == 0
    assert health_pb2.HealthCheckResponse.NOT_SERVING in seen
