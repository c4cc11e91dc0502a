"""The Python client against a real `colabsfm serve` on 127.0.0.1 (the binary of COLABSFM_BIN,
else target/debug or target/release): upload a COLMAP folder and a PLY, merge, register,
read the graph, export, and open the export with pycolmap; refusals raise ColabsfmError.

Run: PYTHONPATH=clients/python python3 -m unittest discover -s clients/python/tests
(scripts/test.sh does, after installing grpcio, protobuf and pycolmap).
"""

import os
import struct
import subprocess
import tempfile
import threading
import unittest
from pathlib import Path

import numpy as np
import pycolmap

from colabsfm_client import Client, ColabsfmError, pb

ROOT = Path(__file__).resolve().parents[3]


def colabsfm_binary() -> str:
    if os.environ.get("COLABSFM_BIN"):
        return os.environ["COLABSFM_BIN"]
    for p in (ROOT / "target/debug/colabsfm", ROOT / "target/release/colabsfm"):
        if p.is_file():
            return str(p)
    raise RuntimeError("no colabsfm binary: run `cargo build` or set COLABSFM_BIN")


def sim3(scale, angles, t):
    """A 4x4 similarity from a scale, XYZ Euler angles (radians) and a translation."""
    cx, cy, cz = np.cos(angles)
    sx, sy, sz = np.sin(angles)
    rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    m = np.eye(4)
    m[:3, :3] = scale * (rz @ ry @ rx)
    m[:3, 3] = t
    return m


def apply(m, xyz):
    return xyz @ m[:3, :3].T + m[:3, 3]


def write_ply(path: Path, xyz, viewpoints):
    with open(path, "w") as f:
        f.write(f"ply\nformat ascii 1.0\nelement vertex {len(xyz)}\n")
        for n in ("x", "y", "z", "vx", "vy", "vz"):
            f.write(f"property double {n}\n")
        f.write("end_header\n")
        for p, v in zip(xyz, viewpoints):
            f.write(" ".join(repr(float(x)) for x in (*p, *v)) + "\n")


def read_merged_ply(data: bytes):
    """xyz and map_index of the server's binary merged.ply."""
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode()
    count = int(next(l.split()[2] for l in header.splitlines() if l.startswith("element vertex")))
    props = [l.split() for l in header.splitlines() if l.startswith("property")]
    fmt = "<" + "".join("d" if t == "double" else "I" for _, t, _ in props)
    names = [n for _, _, n in props]
    rows = list(struct.iter_unpack(fmt, data[end:end + count * struct.calcsize(fmt)]))
    xyz = np.array([[r[names.index(a)] for a in "xyz"] for r in rows])
    index = np.array([r[names.index("map_index")] for r in rows])
    return xyz, index


class Server:
    """`colabsfm serve` on a free loopback port with a fresh data folder and one user key."""

    def __init__(self, folder: Path):
        binary = colabsfm_binary()
        self.key = subprocess.run(
            [binary, "admin", "--data-dir", str(folder), "create-key", "py", "--create-tenant"],
            check=True, capture_output=True, text=True).stdout.strip()
        self.proc = subprocess.Popen(
            [binary, "serve", "--data-dir", str(folder), "--listen", "127.0.0.1:0",
             "--set", "registration.mode=sim3", "--set", "registration.prepare_max_points=3000"],
            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
        found = threading.Event()
        self.address = None

        def read():
            for line in self.proc.stdout:
                if line.startswith("colabsfm listening on "):
                    self.address = line.split()[-1]
                    found.set()

        threading.Thread(target=read, daemon=True).start()
        if not found.wait(60):
            self.stop()
            raise RuntimeError("the server did not start")

    def stop(self):
        self.proc.terminate()
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()


class ClientTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        root = Path(cls.tmp.name)
        subprocess.run([colabsfm_binary(), "dataset", "synth", "--out", str(root / "synth"),
                        "--count", "1", "--small"], check=True, capture_output=True)
        cls.scene = root / "synth" / "scenes" / "synth_000"
        cls.server = Server(root / "data")

    @classmethod
    def tearDownClass(cls):
        cls.server.stop()
        cls.tmp.cleanup()

    def client(self, key=None) -> Client:
        return Client(self.server.address, key or self.server.key, timeout_s=120)

    def test_upload_merge_register_export(self):
        work = Path(self.tmp.name)
        # Map a: the scene's COLMAP folder. Map b: 75 % of its points, moved by a known Sim(3),
        # as PLY with the viewpoints (first camera of each track).
        rec = pycolmap.Reconstruction(str(self.scene))
        ids = sorted(rec.points3D)
        xyz = np.array([rec.points3D[i].xyz for i in ids])
        vps = np.array([rec.images[rec.points3D[i].track.elements[0].image_id].projection_center()
                        for i in ids])
        keep = np.random.default_rng(7).random(len(ids)) < 0.75
        b_from_a = sim3(1.7, (0.4, -0.3, 1.1), (3.0, -1.0, 2.0))
        write_ply(work / "b.ply", apply(b_from_a, xyz[keep]), apply(b_from_a, vps[keep]))

        with self.client() as c:
            a = c.upload(self.scene, name="a", labels={"site": "lab"})
            self.assertEqual((a.format, a.num_points, dict(a.labels)),
                             ("colmap", len(ids), {"site": "lab"}))
            b = c.upload(work / "b.ply", name="b", up=(0.0, 2.0, 0.0), metric=True)
            self.assertEqual((b.format, b.num_points), ("ply", int(keep.sum())))
            self.assertEqual((b.device_frame.up.y, b.device_frame.metric), (1.0, True))
            self.assertFalse(a.HasField("device_frame"))
            jobs = c.wait_merges(b)
            self.assertTrue(jobs and all(j.state == "done" for j in jobs), jobs)
            self.assertEqual([m.name for m in c.maps()], ["a", "b"])
            listed = c.jobs(map_id=b.id)
            self.assertEqual(sorted(j.id for j in listed), sorted(b.merge_job_ids))
            self.assertTrue(all(j.source_map_id == b.id for j in listed), listed)
            self.assertEqual(c.jobs(state="queued"), [])

            g = c.graph()
            self.assertEqual(len(g.components), 1, g)
            node = {n.name: n for n in g.nodes}
            self.assertEqual(node["b"].component_id, a.id)
            comp_from_b = np.array(node["b"].component_from_map.matrix).reshape(4, 4)
            np.testing.assert_allclose(comp_from_b @ b_from_a, np.eye(4), atol=2e-2)

            reg = c.register(b.id, a.id, mode="sim3")
            self.assertEqual(reg.job.state, "done")
            self.assertTrue(reg.registration.quality.accepted, reg.registration.quality)
            a_from_b = np.array(reg.registration.target_from_source.matrix).reshape(4, 4)
            np.testing.assert_allclose(a_from_b @ b_from_a, np.eye(4), atol=2e-2)

            out = c.export(a.id, work / "export")
            merged_xyz, index = read_merged_ply(out.merged_ply.read_bytes())
            self.assertEqual(len(merged_xyz), a.num_points + b.num_points)
            # Each member's COLMAP model opens with pycolmap and holds exactly its points of
            # the merged PLY (members oldest first: index 0 is a, 1 is b).
            for i, m in enumerate((a, b)):
                model = pycolmap.Reconstruction(str(out.colmap_models[m.id]))
                pts = np.array([model.points3D[k].xyz for k in sorted(model.points3D)])
                np.testing.assert_allclose(pts, merged_xyz[index == i], atol=1e-9)
                self.assertEqual(len(model.cameras), 1)
                self.assertGreater(len(model.images), 0)
            text = c.export(a.id, work / "export-text", text=True)
            model = pycolmap.Reconstruction(str(text.colmap_models[b.id]))
            self.assertEqual(len(model.points3D), b.num_points)

    def test_refusals_raise_typed_errors(self):
        with self.client("csfm_not_a_key") as c:
            with self.assertRaises(ColabsfmError) as e:
                c.maps()
            self.assertEqual(e.exception.code, "UNAUTHENTICATED")
        with self.client() as c:
            with self.assertRaises(ColabsfmError) as e:
                c.register("map_missing", "map_missing")
            self.assertEqual(e.exception.code, "NOT_FOUND")
            with self.assertRaises(ColabsfmError) as e:
                c.colmap_model("map_missing")
            self.assertEqual((e.exception.code, e.exception.status), ("not_found", 404))
            with self.assertRaises(ValueError):
                c.upload(Path(self.tmp.name))


if __name__ == "__main__":
    unittest.main()
