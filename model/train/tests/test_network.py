"""Fast checks of the properties the training and the Rust side rely on.

    cd model/train && python -m unittest discover tests
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
import unittest
from pathlib import Path

import numpy as np
import torch

from colabsfm_train import (data, distill, from_onnx, losses, neighbourhoods, pack, prepare,
                            registration)
from colabsfm_train.network import NetworkConfig, RefineRoITr, angle, log_optimal_transport


def random_cloud(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Points on a bumpy sheet with unit normals (float32)."""
    g = torch.Generator().manual_seed(seed)
    xy = torch.rand(n, 2, generator=g) * 4 - 2
    z = 0.3 * torch.sin(2 * xy[:, :1]) * torch.cos(xy[:, 1:])
    pts = torch.cat([xy, z], 1)
    nrm = torch.randn(n, 3, generator=g)
    return pts, nrm / nrm.norm(dim=1, keepdim=True)


def random_rotation(seed: int) -> torch.Tensor:
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(seed),
                                       dtype=torch.float64))
    q = q * torch.sign(torch.diag(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q.float()


class AngleTest(unittest.TestCase):
    def test_matches_atan2_including_edge_cases(self) -> None:
        a = torch.randn(1000, 3, dtype=torch.float64)
        b = torch.randn(1000, 3, dtype=torch.float64)
        b[:10] = a[:10] * 3.0  # parallel
        b[10:20] = -a[10:20] * 0.5  # anti-parallel
        ref = torch.atan2(torch.linalg.cross(a, b).norm(dim=1), (a * b).sum(1))
        self.assertLess(float((angle(a, b) - ref).abs().max()), 1e-3)
        self.assertLess(float((angle(a[10:20], b[10:20]) - math.pi).abs().max()), 1e-3)
        zero = angle(torch.zeros(1, 3), torch.tensor([[1.0, 0.0, 0.0]]))
        self.assertTrue(torch.isfinite(zero).all())

    def test_gradients_are_finite_at_degenerate_inputs(self) -> None:
        a = torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], requires_grad=True)
        b = torch.tensor([[2.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
        angle(a, b).sum().backward()
        self.assertTrue(torch.isfinite(a.grad).all())


class InvarianceTest(unittest.TestCase):
    def test_all_stages_are_rotation_and_translation_invariant(self) -> None:
        torch.manual_seed(0)
        model = RefineRoITr().eval()
        clouds = [random_cloud(400, s) for s in (1, 2)]
        nbs = [neighbourhoods.build(p) for p, _ in clouds]

        def run(rot: torch.Tensor, shift: torch.Tensor) -> list[torch.Tensor]:
            sides = []
            for (p, n), nb in zip(clouds, nbs):
                side = {"points": p @ rot.T + shift, "normals": n @ rot.T, "knn": nb.knn,
                        "superpoints": nb.superpoints, "upsample": nb.upsample}
                side["point_features"], side["superpoint_features"] = model.encode(
                    side["points"], side["normals"], nb.knn, nb.superpoints, nb.superpoint_knn,
                    nb.patches)
                sides.append(side)
            with torch.no_grad():
                scores, _, _, fs, ft = model.coarse(*sides)
                la = model.fine(fs, ft, nbs[0].patches[:5], nbs[1].patches[:5])
            return [sides[0]["point_features"], scores, fs, la]

        with torch.no_grad():
            base = run(torch.eye(3), torch.zeros(3))
            moved = run(random_rotation(3), torch.tensor([5.0, -2.0, 1.0]))
        for a, b in zip(base, moved):
            self.assertLess(float((a - b).abs().max()), 1e-3)


class SinkhornTest(unittest.TestCase):
    def test_marginals(self) -> None:
        scores = torch.randn(4, 64, 50, generator=torch.Generator().manual_seed(0)) * 3
        p = log_optimal_transport(scores, torch.tensor(1.0), 100).exp()
        self.assertLess(float((p[:, :-1, :].sum(2) - 1).abs().max()), 1e-3)
        self.assertLess(float((p[:, :, :-1].sum(1) - 1).abs().max()), 1e-4)
        self.assertLess(float((p[:, -1, :].sum(1) - 50).abs().max()), 1e-2)


class LossTest(unittest.TestCase):
    def test_circle_loss_has_finite_gradients_with_empty_rows(self) -> None:
        fs = torch.randn(6, 8, requires_grad=True)
        ft = torch.randn(5, 8)
        overlap = torch.zeros(6, 5)
        overlap[0, 1], overlap[2, 3] = 0.5, 0.05  # row 2: neither positive nor negative
        loss = losses.circle_loss(fs / fs.norm(dim=1, keepdim=True),
                                  ft / ft.norm(dim=1, keepdim=True), overlap)
        loss.backward()
        self.assertTrue(torch.isfinite(loss) and torch.isfinite(fs.grad).all())

    def test_radius_labels(self) -> None:
        src = torch.tensor([[[0.0, 0, 0], [1.0, 0, 0], [3.0, 0, 0]]])
        tgt = torch.tensor([[[0.05, 0, 0], [0.08, 0, 0], [1.15, 0, 0]]])
        pos, rows_free, cols_free = losses.radius_labels(src, tgt)
        # Row 0 has two positives; row 1 is 0.15 from its nearest (unlabelled); row 2 is free.
        self.assertEqual(pos[0].tolist(), [[True, True, False], [False, False, False],
                                           [False, False, False]])
        self.assertEqual(rows_free[0].tolist(), [False, False, True])
        self.assertEqual(cols_free[0].tolist(), [False, False, False])

    def test_radius_nll_is_smallest_when_mass_sits_on_positives(self) -> None:
        src = torch.rand(2, 16, 3, generator=torch.Generator().manual_seed(3))
        tgt = src + 0.01
        pos, rows_free, cols_free = losses.radius_labels(src, tgt)
        eye = torch.eye(16).expand(2, 16, 16)
        good = log_optimal_transport(eye * 20.0, torch.tensor(0.0), 50)
        bad = log_optimal_transport(eye.flip(2) * 20.0, torch.tensor(0.0), 50)
        self.assertLess(float(losses.radius_nll(good, pos, rows_free, cols_free)),
                        float(losses.radius_nll(bad, pos, rows_free, cols_free)))
        scores = torch.zeros(2, 16, 16, requires_grad=True)
        loss = losses.radius_nll(log_optimal_transport(scores, torch.tensor(1.0), 10), pos,
                                 torch.ones(2, 16, dtype=torch.bool), cols_free)
        loss.backward()
        self.assertTrue(torch.isfinite(loss) and torch.isfinite(scores.grad).all())

    def test_patch_overlap_of_identical_clouds(self) -> None:
        p, _ = random_cloud(300, 4)
        nb = neighbourhoods.build(p)
        ident = torch.arange(300)
        ov = losses.patch_overlaps(nb.patches, nb.patches, ident, ident)
        self.assertTrue(torch.allclose(torch.diagonal(ov), torch.ones(ov.shape[0])))


class PrepareTest(unittest.TestCase):
    def test_robust_unit_of_a_clean_box_and_with_far_outliers(self) -> None:
        rng = np.random.default_rng(1)
        box = rng.uniform([-4, -2, -1], [4, 2, 1], (4000, 3))
        plain = np.sqrt(np.linalg.eigvalsh(np.cov(box.T, bias=True)).max()) / np.sqrt(2)
        self.assertAlmostEqual(prepare.robust_scale(box).unit, plain, places=9)
        far = rng.standard_normal((100, 3))
        far = 300 * far / np.linalg.norm(far, axis=1, keepdims=True)
        noisy = prepare.robust_scale(np.vstack([box, far]))
        self.assertLess(abs(noisy.unit / plain - 1), 0.05)

    def test_neighbourhood_contract(self) -> None:
        p, _ = random_cloud(500, 5)
        nb = neighbourhoods.build(p)
        self.assertFalse((nb.knn == torch.arange(500)[:, None]).any())
        self.assertTrue((nb.patches[:, 0] == nb.superpoints).all())
        self.assertEqual(tuple(nb.patches.shape), (500 // 16, 64))
        self.assertEqual(len(set(nb.superpoints.tolist())), nb.superpoints.shape[0])


class TieOrderTest(unittest.TestCase):
    def test_equal_distances_are_ordered_by_index(self) -> None:
        # 30 copies of one point among others: every tie must come out in index order, also
        # when the ties reach past the KD-tree's extra neighbours.
        rng = np.random.default_rng(3)
        pts = rng.normal(size=(200, 3))
        dup = rng.choice(200, 30, replace=False)
        pts[dup] = pts[dup[0]]
        t = torch.from_numpy(pts).float()
        got = neighbourhoods.nearest(t, t, 20).numpy()
        p64 = t.double().numpy()
        for r in range(200):
            d2 = ((p64 - p64[r]) ** 2).sum(-1)
            want = np.lexsort((np.arange(200), d2))[:20]
            np.testing.assert_array_equal(got[r], want)


class SelectionTest(unittest.TestCase):
    """The mirror of the Rust ``select_coarse`` tests (``model/src/network/select.rs``)."""

    def test_a_limit_per_superpoint_spreads_the_selection(self) -> None:
        s = np.array([[0.9, 0.8, 0.7], [0.6, 0.1, 0.2], [0.3, 0.5, 0.4]], np.float32)
        pairs = lambda limit, k=3: list(zip(*(a.tolist() for a in
                                              registration.select_coarse(s, k, limit))))
        self.assertEqual(pairs(None), [(0, 0), (0, 1), (0, 2)])
        self.assertEqual(pairs(1), [(0, 0), (2, 1), (1, 2)])
        self.assertEqual(pairs(2), [(0, 0), (0, 1), (1, 0)])
        self.assertEqual(len(pairs(1, 9)), 3)
        self.assertEqual(pairs(5, 5), pairs(None, 5))


class DistillTest(unittest.TestCase):
    def test_student_copies_the_kept_blocks_and_trains_only_its_refinement(self) -> None:
        torch.manual_seed(0)
        teacher = RefineRoITr().eval()
        student = distill.student_from(teacher, 2, [0, 3])
        self.assertEqual(student.cfg.refine_layers, 2)
        for i, k in enumerate([0, 3]):
            for a, b in zip(student.refinement.self_layers[i].parameters(),
                            teacher.refinement.self_layers[k].parameters()):
                self.assertTrue(torch.equal(a, b))
        trainable = {n for n, p in student.named_parameters() if p.requires_grad}
        self.assertTrue(trainable)
        self.assertTrue(all(n.startswith("refinement.") or n == "dustbin" for n in trainable))
        frozen = {k: v for k, v in teacher.state_dict().items()
                  if not k.startswith("refinement.self_layers.")
                  and not k.startswith("refinement.cross_layers.")}
        self.assertTrue(all(torch.equal(student.state_dict()[k], v) for k, v in frozen.items()))
        with self.assertRaises(SystemExit):
            distill.student_from(teacher, 2, [0, 4])

    def test_soft_cross_entropy_is_smallest_at_the_teacher(self) -> None:
        g = torch.Generator().manual_seed(3)
        scores = torch.randn(4, 6, 7, generator=g)
        teacher = log_optimal_transport(scores, torch.tensor(0.5), 10)
        other = log_optimal_transport(scores + torch.randn(4, 6, 7, generator=g),
                                      torch.tensor(0.5), 10)
        at_teacher = distill.soft_cross_entropy(teacher, teacher)
        self.assertLess(float(at_teacher), float(distill.soft_cross_entropy(teacher, other)))
        self.assertGreater(float(at_teacher), 0.0)  # the entropy of the teacher's rows


class FromOnnxTest(unittest.TestCase):
    """``from_onnx`` rebuilds the committed random-weight parity model (``make_tiny_checkpoint``,
    seed 7) exactly from its ONNX files, and refuses graph files the manifest does not name."""

    MANIFEST = (Path(__file__).resolve().parents[2]
                / "tests/fixtures/network/parity-tiny-random.json")

    def test_rebuilds_the_tiny_parity_model_exactly(self) -> None:
        model = from_onnx.rebuild(self.MANIFEST)
        torch.manual_seed(7)
        cfg = NetworkConfig(**json.loads(self.MANIFEST.read_text())["config"])
        want = RefineRoITr(cfg).state_dict()
        got = model.state_dict()
        self.assertEqual(set(got), set(want))
        for k, v in want.items():
            self.assertTrue(torch.equal(got[k], v), k)

    def test_a_graph_file_of_other_bytes_is_refused(self) -> None:
        doc = json.loads(self.MANIFEST.read_text())
        with tempfile.TemporaryDirectory() as tmp:
            for g in ("encoder", "coarse", "fine"):
                shutil.copy(self.MANIFEST.parent / doc["graphs"][g]["file"], tmp)
            doc["graphs"]["fine"]["sha256"] = "00" * 32
            path = Path(tmp) / self.MANIFEST.name
            path.write_text(json.dumps(doc))
            with self.assertRaisesRegex(ValueError, "graphs.fine.sha256"):
                from_onnx.rebuild(path)


if __name__ == "__main__":
    unittest.main()


class PackTest(unittest.TestCase):
    def test_round_robin_takes_every_scene_in_turn(self) -> None:
        def rec(scene: str, i: int) -> data.PairRecord:
            return data.PairRecord(path=Path(f"/x/set1/{scene}_{i}"), name=f"{scene}_{i}",
                                   scene=scene, kind="trajectory", mode="se3", overlap=0.5,
                                   scale=1.0, rotation=np.eye(3), translation=np.zeros(3))
        records = [rec("b", 0), rec("b", 1), rec("b", 2), rec("a", 0)]
        self.assertEqual([r.name for r in pack.round_robin(records)],
                         ["a_0", "b_0", "b_1", "b_2"])
        self.assertEqual(pack.packed_name(records[0]), "set1.b_0")
