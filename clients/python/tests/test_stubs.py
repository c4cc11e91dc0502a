"""The committed gRPC stubs are what generate.sh makes from proto/ (needs grpcio-tools)."""

import filecmp
import subprocess
import tempfile
import unittest
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]


class StubsTest(unittest.TestCase):
    def test_committed_stubs_match_the_proto(self):
        with tempfile.TemporaryDirectory() as out:
            subprocess.run(["bash", str(HERE / "generate.sh"), out], check=True)
            committed = HERE / "colabsfm_client" / "_proto" / "colabsfm" / "v1"
            fresh = Path(out) / "colabsfm" / "v1"
            names = sorted(p.name for p in committed.iterdir() if p.suffix in (".py", ".pyi"))
            self.assertEqual(names, sorted(p.name for p in fresh.iterdir()
                                           if p.suffix in (".py", ".pyi")))
            _, mismatch, errors = filecmp.cmpfiles(committed, fresh, names, shallow=False)
            self.assertEqual((mismatch, errors), ([], []),
                             "stale stubs: run clients/python/generate.sh")


if __name__ == "__main__":
    unittest.main()
