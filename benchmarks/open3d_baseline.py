#!/usr/bin/env python3
"""Open3D FPFH + RANSAC (+ ICP polish) on colabsfm pair folders: the external baseline.

Reads the pair layout written by `colabsfm dataset make` (OUT/index.json, OUT/<pair>/{source,target}/
COLMAP binary models), registers each pair with Open3D's strongest classical recipe we know, and
writes the estimated transforms (target_from_source, 4x4 row-major, in the maps' own frames) and
wall times to a JSON file. Metrics are computed by `colabsfm bench --external FILE` so that both
methods are scored by exactly the same code.

Recipe (per pair, on 2 cores):
  * scale normalisation as colabsfm does (centre, divide by a robust sigma/sqrt(2); SE(3) uses the
    source's unit for both clouds, Sim(3) each cloud's own), so thresholds mean the same thing;
  * voxel down-sampling, normals (hybrid radius/kNN), FPFH (radius 5 voxels);
  * registration_ransac_based_on_feature_matching with mutual filter, edge-length (0.9 for SE(3),
    0.6 for Sim(3): the normalised clouds still differ by a scale) and distance checkers, 100k
    iterations / 0.999 confidence, with_scaling for Sim(3);
  * ICP polish: point-to-plane for SE(3), point-to-point with scaling for Sim(3).

Parameters were chosen on held-out pairs (`colabsfm dataset make --seed 1000`), not on the pairs
reported: voxel 0.02 / 0.05 / 0.08 / 0.1 / 0.13 / 0.17 gave SE(3) RR 5 / 20 / 32 / 41 / 34 / 24 %;
in Sim(3) an edge-length bound of 0.9 / 0.75 / 0.6 / none gave 0 / 7 / 10 / 0 %, and dropping the
scaled ICP polish lowered it.

Needs: pip install open3d numpy (not part of CI; Debian also needs libusb-1.0-0 and libgomp1).
"""
import argparse
import json
import struct
import time
from pathlib import Path

import numpy as np
import open3d as o3d


def read_points3d_bin(path: Path) -> np.ndarray:
    data = path.read_bytes()
    (n,) = struct.unpack_from("<Q", data, 0)
    off = 8
    pts = np.empty((n, 3), dtype=np.float64)
    for i in range(n):
        _pid, x, y, z = struct.unpack_from("<Qddd", data, off)
        off += 8 + 24 + 3 + 8
        (tl,) = struct.unpack_from("<Q", data, off)
        off += 8 + 8 * tl
        pts[i] = (x, y, z)
    return pts


def robust_unit(pts: np.ndarray):
    """Median centre; sigma over points within the 95th percentile radius; unit = sigma/sqrt(2)."""
    c = np.median(pts, axis=0)
    d = np.linalg.norm(pts - c, axis=1)
    keep = pts[d <= np.quantile(d, 0.95)]
    x = keep - keep.mean(axis=0)
    s = np.linalg.svd(x, compute_uv=False)[0] / np.sqrt(len(keep))
    return c, s / np.sqrt(2.0)


def to_pcd(pts):
    p = o3d.geometry.PointCloud()
    p.points = o3d.utility.Vector3dVector(pts)
    return p


def preprocess(pcd, voxel):
    down = pcd.voxel_down_sample(voxel)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(
        down, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100)
    )
    return down, fpfh


def register(src_pts, tgt_pts, mode, voxel, seed, sim3_edge, sim3_icp):
    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    cs, us = robust_unit(src_pts)
    ct, ut = robust_unit(tgt_pts)
    if mode == "se3":
        ut = us
    s_n = (src_pts - cs) / us
    t_n = (tgt_pts - ct) / ut
    src, fs = preprocess(to_pcd(s_n), voxel)
    tgt, ft = preprocess(to_pcd(t_n), voxel)
    dist = 1.5 * voxel
    scaling = mode == "sim3"
    # The edge-length checker assumes a rigid motion; under Sim(3) the normalised clouds still
    # differ by a scale, so its similarity bound is loosened there (--sim3-edge).
    edge = 0.9 if mode == "se3" else sim3_edge
    checkers = [reg.CorrespondenceCheckerBasedOnDistance(dist)]
    if edge > 0:
        checkers.insert(0, reg.CorrespondenceCheckerBasedOnEdgeLength(edge))
    res = reg.registration_ransac_based_on_feature_matching(
        src, tgt, fs, ft, True, dist,
        reg.TransformationEstimationPointToPoint(scaling), 3,
        checkers,
        reg.RANSACConvergenceCriteria(100000, 0.999),
    )
    T = res.transformation
    if scaling and not sim3_icp:
        return back_to_maps(T, cs, us, ct, ut)
    if scaling:
        icp = reg.registration_icp(src, tgt, voxel, T, reg.TransformationEstimationPointToPoint(True),
                                   reg.ICPConvergenceCriteria(max_iteration=50))
    else:
        icp = reg.registration_icp(src, tgt, voxel, T, reg.TransformationEstimationPointToPlane(),
                                   reg.ICPConvergenceCriteria(max_iteration=50))
    return back_to_maps(icp.transformation, cs, us, ct, ut)


def back_to_maps(T, cs, us, ct, ut):
    """Back to map frames: target_from_source = D_t^-1 * T * D_s, D(x) = (x - c)/u."""
    Ds = np.eye(4); Ds[:3, :3] /= us; Ds[:3, 3] = -cs / us
    Dt_inv = np.eye(4); Dt_inv[:3, :3] *= ut; Dt_inv[:3, 3] = ct
    return Dt_inv @ T @ Ds


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pairs", required=True, type=Path)
    ap.add_argument("--out", required=True, type=Path)
    # Voxel size swept on held-out pairs (`dataset make --seed 1000`): 0.02 / 0.05 / 0.08 / 0.1 /
    # 0.13 / 0.17 gave SE(3) RR 5 / 20 / 32 / 41 / 34 / 24 %; 0.1 is Open3D's best there.
    ap.add_argument("--voxel", type=float, default=0.1, help="voxel size in normalised units")
    ap.add_argument("--sim3-edge", type=float, default=0.6,
                    help="edge-length checker similarity in Sim(3) mode (0 = no checker)")
    ap.add_argument("--sim3-icp", type=int, default=1,
                    help="1: scaled point-to-point ICP polish in Sim(3) mode, 0: none")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    try:
        o3d.utility.set_verbosity_level(o3d.utility.VerbosityLevel.Error)
    except Exception:
        pass
    names = json.loads((args.pairs / "index.json").read_text())
    if isinstance(names, dict):
        names = names.get("pairs", [])
    clouds = {}
    for name in names:
        d = args.pairs / name
        clouds[name] = (read_points3d_bin(d / "source" / "points3D.bin"),
                        read_points3d_bin(d / "target" / "points3D.bin"),
                        json.loads((d / "gt.json").read_text())["mode"])
    runs = []
    for run in range(args.runs):
        out = {}
        for name in names:
            s, t, mode = clouds[name]
            t0 = time.perf_counter()
            M = register(s, t, mode, args.voxel, seed=run, sim3_edge=args.sim3_edge, sim3_icp=bool(args.sim3_icp))
            ok = bool(np.all(np.isfinite(M)))
            out[name] = {"matrix": M.tolist() if ok else None,
                         "runtime_ms": (time.perf_counter() - t0) * 1e3}
        runs.append(out)
        print(f"open3d run {run + 1}/{args.runs} done", flush=True)
    args.out.write_text(json.dumps({"method": "open3d-fpfh-ransac-icp", "runs": runs}))


if __name__ == "__main__":
    main()
