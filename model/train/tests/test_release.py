"""Tests of the training package that need only the standard library (no PyTorch, no numpy),
so they run in CI: ``scripts/test.sh`` runs this file; ``test_network.py`` needs PyTorch.

    PYTHONPATH=model/train python3 -m unittest model/train/tests/test_release.py
"""

from __future__ import annotations

import unittest


class ReleaseTest(unittest.TestCase):
    def test_default_only_when_not_worse_in_both_modes(self) -> None:
        from colabsfm_train import release

        def res(se3: float, sim3: float) -> dict:
            return {"modes": {"se3": {"registration_recall": se3},
                              "sim3": {"registration_recall": sim3}}}

        def pick(**results: dict) -> str:
            return release.decide(results)[0]

        self.assertEqual(pick(fpfh=res(0.5, 0.5), network=res(0.6, 0.5)), "network")
        self.assertEqual(pick(fpfh=res(0.5, 0.3), network=res(0.6, 0.2)), "fpfh")
        self.assertEqual(pick(fpfh=res(0.5, 0.3), network=res(0.1, 0.9)), "fpfh")
        # hybrid qualifies and beats the network, which does not qualify
        self.assertEqual(pick(fpfh=res(0.5, 0.4), network=res(0.3, 0.3),
                              hybrid=res(0.6, 0.5)), "hybrid")
        # equal RR: the cheaper method
        self.assertEqual(pick(fpfh=res(0.5, 0.4), network=res(0.6, 0.5),
                              hybrid=res(0.6, 0.5)), "network")
        self.assertEqual(pick(fpfh=res(0.5, 0.4), hybrid=res(0.5, 0.4)), "fpfh")


if __name__ == "__main__":
    unittest.main()
