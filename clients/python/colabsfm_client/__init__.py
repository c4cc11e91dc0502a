"""A typed Python client of a colabsfm server.

Maps go up and the graph comes back over gRPC (``colabsfm.v1.MapService``, stubs generated
from ``proto/`` into ``colabsfm_client._proto``); merged maps and COLMAP exports come from the
REST routes of the same port (``/v1/...``). Every call sends the API key in the
``authorization`` header (gRPC metadata), never in a URL.

    from colabsfm_client import Client

    with Client("127.0.0.1:50051", key) as c:
        a = c.upload("mapA/sparse")          # a COLMAP folder (bin or txt) or a .ply file
        b = c.upload("mapB.ply", name="b")   # merged with the tenant's other maps
        c.wait_merges(b)
        graph = c.graph()
        c.export(graph.components[0].id, "out/")   # merged.ply, transforms.json, maps/<name>/
"""

from __future__ import annotations

import io
import json
import tarfile
import time
import urllib.error
import urllib.request
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Mapping, Optional, Sequence

import grpc

from colabsfm_client._proto.colabsfm.v1 import colabsfm_pb2 as pb
from colabsfm_client._proto.colabsfm.v1 import colabsfm_pb2_grpc as pb_grpc

__all__ = ["Client", "ColabsfmError", "Export", "pb"]

CHUNK = 1 << 20
COLMAP_FILES = ("cameras", "images", "points3D")


class ColabsfmError(Exception):
    """A request the server refused or failed: ``code`` is the gRPC status code name
    (``INVALID_ARGUMENT``, ...) or, for REST calls, the problem's ``code`` (``invalid_argument``);
    ``status`` the HTTP status for REST calls."""

    def __init__(self, code: str, message: str, status: Optional[int] = None):
        super().__init__(f"{code}: {message}")
        self.code = code
        self.message = message
        self.status = status


@dataclass(frozen=True)
class Export:
    """What :meth:`Client.export` wrote."""

    component_id: str
    merged_ply: Path
    transforms: Path
    colmap_models: Mapping[str, Path]  # map id -> folder


class Client:
    """A connection to one server (``host:port``, plain HTTP/2) with one API key."""

    def __init__(self, address: str, key: str, timeout_s: float = 300.0):
        if not key:
            raise ValueError("an API key is needed")
        self._address = address
        self._key = key
        self._timeout = timeout_s
        self._channel = grpc.insecure_channel(
            address,
            options=[("grpc.max_send_message_length", 64 << 20),
                     ("grpc.max_receive_message_length", 64 << 20)],
        )
        self._stub = pb_grpc.MapServiceStub(self._channel)

    def close(self) -> None:
        self._channel.close()

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------------------ gRPC

    def _metadata(self, extra: Sequence[tuple] = ()) -> list:
        return [("authorization", f"Bearer {self._key}"), *extra]

    def _call(self, method, request, extra: Sequence[tuple] = ()):
        """One call; RESOURCE_EXHAUSTED with a ``retry-after`` (a full queue) is retried after it
        until the timeout, every other failure raises :class:`ColabsfmError`."""
        deadline = time.monotonic() + self._timeout
        while True:
            req = request() if callable(request) else request
            try:
                return method(req, metadata=self._metadata(extra), timeout=self._timeout)
            except grpc.RpcError as e:
                retry = _retry_after(e)
                if (e.code() == grpc.StatusCode.RESOURCE_EXHAUSTED and retry is not None
                        and time.monotonic() + retry < deadline):
                    time.sleep(retry)
                    continue
                raise ColabsfmError(e.code().name, e.details() or "") from None

    def upload(self, path: str | Path, name: Optional[str] = None,
               labels: Optional[Mapping[str, str]] = None, auto_merge: bool = True,
               up: Optional[tuple[float, float, float]] = None, metric: bool = False,
               up_accuracy_deg: float = 0.0, scale_accuracy: float = 0.0) -> pb.Map:
        """Uploads a COLMAP model folder (``cameras``, ``images``, ``points3D``, all ``.bin`` or
        all ``.txt``) or a ``.ply`` file. ``up`` (the up direction in the map's frame, e.g.
        ``(0, 1, 0)`` for an XR runtime's world frame) and ``metric`` (its units are metres)
        are the device frame; the accuracies default to the server's (2°, 5 %) when 0. A retry
        (after a full queue) carries the same idempotency key, so it never stores a second
        copy."""
        path = Path(path)
        data, fmt = _upload_bytes(path)
        if up is None and (metric or up_accuracy_deg or scale_accuracy):
            raise ValueError("metric and the accuracies describe a device frame: give up too")
        frame = None if up is None else pb.DeviceFrame(
            up=pb.Vec3(x=float(up[0]), y=float(up[1]), z=float(up[2])), metric=metric,
            up_accuracy_deg=up_accuracy_deg, scale_accuracy=scale_accuracy,
        )
        header = pb.UploadHeader(
            name=name or path.stem, format=fmt,
            options=pb.UploadOptions(auto_merge=auto_merge), labels=dict(labels or {}),
            device_frame=frame,
        )

        def messages() -> Iterator[pb.UploadMapRequest]:
            yield pb.UploadMapRequest(header=header)
            for i in range(0, len(data), CHUNK):
                yield pb.UploadMapRequest(chunk=data[i:i + CHUNK])

        key = ("idempotency-key", f"py-{uuid.uuid4().hex}")
        return self._call(self._stub.UploadMap, messages, extra=[key])

    def maps(self) -> list[pb.Map]:
        """Every map of the key's tenant, oldest first (all pages)."""
        out, token = [], ""
        while True:
            page = self._call(self._stub.ListMaps, pb.ListMapsRequest(page_token=token))
            out.extend(page.maps)
            token = page.next_page_token
            if not token:
                return out

    def delete(self, map_id: str) -> None:
        self._call(self._stub.DeleteMap, pb.DeleteMapRequest(id=map_id))

    def register(self, source_map_id: str, target_map_id: str, mode: str = "",
                 method: str = "") -> pb.RegisterResponse:
        """Registers two stored maps and waits for the result (``target_from_source``)."""
        req = pb.RegisterRequest(source_map_id=source_map_id, target_map_id=target_map_id,
                                 mode=mode, method=method)
        resp = self._call(self._stub.Register, req)
        if resp.job.state not in ("done", "failed"):
            job = self.wait_job(resp.job.id)
            if job.state == "done":
                reg = self._call(self._stub.GetRegistration,
                                 pb.GetRegistrationRequest(id=job.registration_id))
                return pb.RegisterResponse(job=job, registration=reg)
            return pb.RegisterResponse(job=job)
        return resp

    def wait_job(self, job_id: str) -> pb.Job:
        """Polls a job until it is done or failed (at most the client's timeout)."""
        deadline = time.monotonic() + self._timeout
        while True:
            job = self._call(self._stub.GetJob, pb.GetJobRequest(id=job_id))
            if job.state in ("done", "failed"):
                return job
            if time.monotonic() > deadline:
                raise ColabsfmError("DEADLINE_EXCEEDED", f"job {job_id} is still {job.state}")
            time.sleep(0.05)

    def jobs(self, state: str = "", map_id: str = "") -> list[pb.Job]:
        """The key's tenant's jobs, newest first (all pages), optionally only those in
        ``state`` ("queued", "running", "done", "failed") or registering ``map_id``."""
        out, token = [], ""
        while True:
            page = self._call(self._stub.ListJobs, pb.ListJobsRequest(
                state=state, map_id=map_id, page_token=token))
            out.extend(page.jobs)
            token = page.next_page_token
            if not token:
                return out

    def wait_merges(self, m: pb.Map) -> list[pb.Job]:
        """Waits for the merge jobs an upload started."""
        return [self.wait_job(j) for j in m.merge_job_ids]

    def graph(self) -> pb.Graph:
        """The merged-map graph of the key's tenant."""
        resp = self._call(self._stub.GetGraph, pb.GetGraphRequest())
        if not resp.graphs:
            return pb.Graph()
        return resp.graphs[0]

    # ------------------------------------------------------------------------------ REST

    def _get(self, path: str) -> bytes:
        req = urllib.request.Request(f"http://{self._address}/v1{path}",
                                     headers={"authorization": f"Bearer {self._key}"})
        try:
            with urllib.request.urlopen(req, timeout=self._timeout) as r:
                return r.read()
        except urllib.error.HTTPError as e:
            try:
                problem = json.loads(e.read())
            except ValueError:
                problem = {}
            raise ColabsfmError(problem.get("code", "http"), problem.get("detail", str(e)),
                                status=e.code) from None

    def merged_ply(self, component_id: str) -> bytes:
        """A component's merged map as binary PLY (a ``map_index`` per point)."""
        return self._get(f"/graph/components/{component_id}/merged.ply")

    def colmap_model(self, map_id: str, frame: str = "component", text: bool = False) -> bytes:
        """A map's geometry-only COLMAP model as a tar (see its ``README.txt``)."""
        fmt = "txt" if text else "bin"
        return self._get(f"/maps/{map_id}/colmap?frame={frame}&format={fmt}")

    def export(self, component_id: str, out: str | Path, text: bool = False) -> Export:
        """Writes ``merged.ply``, ``transforms.json`` (each member's ``component_from_map``)
        and ``maps/<map id>/`` (each member's COLMAP model in the component frame) to ``out``."""
        out = Path(out)
        graph = self.graph()
        members = [n for n in graph.nodes if n.component_id == component_id]
        if not members:
            raise ColabsfmError("not_found", f"no component {component_id!r} in the graph")
        out.mkdir(parents=True, exist_ok=True)
        merged = out / "merged.ply"
        merged.write_bytes(self.merged_ply(component_id))
        transforms = out / "transforms.json"
        transforms.write_text(json.dumps({
            "component_id": component_id,
            "maps": [{"map_id": n.map_id, "name": n.name,
                      "component_from_map": {"scale": n.component_from_map.scale,
                                             "matrix": list(n.component_from_map.matrix)}}
                     for n in members],
        }, indent=2) + "\n")
        models = {}
        for n in members:
            folder = out / "maps" / n.map_id
            _unpack(self.colmap_model(n.map_id, text=text), folder)
            models[n.map_id] = folder
        return Export(component_id, merged, transforms, models)


def _retry_after(e: grpc.RpcError) -> Optional[float]:
    for k, v in (e.trailing_metadata() or ()):
        if k == "retry-after":
            try:
                return max(0.0, float(v))
            except ValueError:
                return None
    return None


def _upload_bytes(path: Path) -> tuple[bytes, int]:
    if path.is_dir():
        for ext in ("bin", "txt"):
            files = [path / f"{n}.{ext}" for n in COLMAP_FILES]
            if all(f.is_file() for f in files):
                buf = io.BytesIO()
                with tarfile.open(fileobj=buf, mode="w") as tar:
                    for f in files:
                        tar.add(f, arcname=f.name)
                return buf.getvalue(), pb.MAP_FORMAT_COLMAP_TAR
        raise ValueError(f"{path}: no COLMAP model (cameras, images, points3D as .bin or .txt)")
    if path.suffix.lower() == ".ply":
        return path.read_bytes(), pb.MAP_FORMAT_PLY
    raise ValueError(f"{path}: expected a COLMAP model folder or a .ply file")


def _unpack(tar_bytes: bytes, folder: Path) -> None:
    """Extracts the server's export archive: plain files only, no paths."""
    folder.mkdir(parents=True, exist_ok=True)
    with tarfile.open(fileobj=io.BytesIO(tar_bytes)) as tar:
        for m in tar.getmembers():
            if not m.isfile() or "/" in m.name or m.name in ("", ".", ".."):
                raise ColabsfmError("invalid_archive", f"unexpected entry {m.name!r}")
            src = tar.extractfile(m)
            (folder / m.name).write_bytes(src.read() if src else b"")
