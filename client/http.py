"""The HTTP client (httpx): sessions, frames, the stateless localize."""

from __future__ import annotations

import json

import httpx

from client.results import ClientError, Closing, Estimate, Frame, SessionInfo, error_for
from sbev.camera import StereoRig


def _raise_for(r: httpx.Response) -> None:
    if r.status_code < 400:
        return
    try:
        err = r.json()["error"]
        code, message = err["code"], err["message"]
    except (ValueError, KeyError, TypeError):
        code, message = "http_error", r.text[:200]
    raise error_for(r.status_code, code, message)


class LocalizationClient(Closing):
    """``with LocalizationClient("http://host:8000", api_key=...) as c: sid = c.create_session(...)``"""

    def __init__(self, base_url: str, api_key: str | None = None, timeout_s: float = 30.0):
        headers = {"X-API-Key": api_key} if api_key else {}
        self._http = httpx.Client(base_url=base_url.rstrip("/"), headers=headers, timeout=timeout_s)

    def close(self) -> None:
        self._http.close()

    def _call(self, method: str, path: str, **kwargs) -> httpx.Response:
        try:
            r = self._http.request(method, path, **kwargs)
        except httpx.HTTPError as exc:
            raise ClientError("unreachable", "transport", str(exc)) from None
        _raise_for(r)
        return r

    def create_session(
        self,
        vehicle_id: str,
        calibration: StereoRig | None = None,
        initial_pose: tuple[float, float, float] | None = None,
        initial_gnss: tuple[float, float, float] | None = None,
    ) -> SessionInfo:
        """Open a session; ``initial_gnss`` is (x_m, y_m, sigma_m)."""
        body: dict = {"vehicle_id": vehicle_id}
        if calibration is not None:
            body["calibration"] = json.loads(calibration.model_dump_json())
        if initial_pose is not None:
            body["initial_pose"] = {"pose": dict(zip(("x", "y", "theta"), map(float, initial_pose), strict=True))}
        if initial_gnss is not None:
            body["initial_gnss"] = dict(zip(("x_m", "y_m", "sigma_m"), map(float, initial_gnss), strict=True))
        d = self._call("POST", "/v1/sessions", json=body).json()
        return SessionInfo(d["session_id"], d["vehicle_id"], d["map_version"], d["frames"])

    def session(self, session_id: str) -> dict:
        return self._call("GET", f"/v1/sessions/{session_id}").json()

    def close_session(self, session_id: str) -> None:
        self._call("DELETE", f"/v1/sessions/{session_id}")

    def send_frame(self, session_id: str, frame: Frame) -> Estimate:
        files = {name: (f"{name}.png", data, "image/png") for name, data in frame.encoded().items()}
        r = self._call(
            "POST", f"/v1/sessions/{session_id}/frames", data={"meta": json.dumps(frame.meta())}, files=files or None
        )
        return Estimate.from_json(r.json())

    def localize(self, sbev=None, left=None, right=None, calibration: StereoRig | None = None) -> Estimate:
        """One frame without a session (an S-BEV, or a stereo pair with its calibration)."""
        frame = Frame(0.0, left=left, right=right, sbev=sbev)
        files = {name: (f"{name}.png", data, "image/png") for name, data in frame.encoded().items()}
        data = {"meta": json.dumps({"calibration": json.loads(calibration.model_dump_json())})} if calibration else None
        return Estimate.from_json(self._call("POST", "/v1/localize", data=data, files=files).json())

    def map_info(self) -> dict:
        return self._call("GET", "/v1/map").json()
