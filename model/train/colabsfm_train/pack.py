"""Pack training pairs into a folder small enough to travel (e.g. to a remote GPU machine).

    python -m colabsfm_train.pack --data scratch/train11 scratch/train12 --val scratch/val \\
        --init scratch/r2/checkpoint.pt --out ../../.pack --max-mib 40

Writes ``OUT/train`` and ``OUT/val`` in the layout of ``colabsfm dataset make`` (``index.json``,
one folder per pair, named ``<dataset folder>.<pair>``, with ``gt.json`` and the ``train/*.npy`` that :mod:`data` reads: points,
viewpoints and scene ids of both clouds; not the estimated normals, which training recomputes,
nor the COLMAP models), plus ``OUT/init.pt`` (the ``--init`` weights without optimiser state)
and ``OUT/PACK.json`` (what was packed, from where, and its size). Validation pairs are packed
first (all, or ``--max-val-pairs`` of them taken round-robin over scenes); training pairs are then taken round-robin over scenes (each scene's pairs in
index order) until the next pair would pass ``--max-mib`` in all, so a smaller budget keeps every
scene with fewer pairs.
"""

from __future__ import annotations

import argparse
import json
import shutil
from collections import defaultdict
from pathlib import Path

import torch

from . import data

#: The files of a pair that training reads (``data._load_side`` and ``read_index``).
PAIR_FILES = ("gt.json",) + tuple(
    f"train/{side}_{what}.npy" for side in ("source", "target")
    for what in ("points", "viewpoints", "scene_ids"))


def pair_bytes(record: data.PairRecord) -> int:
    """Bytes of the packed files of one pair."""
    return sum((record.path / f).stat().st_size for f in PAIR_FILES)


def packed_name(record: data.PairRecord) -> str:
    """``<dataset folder>.<pair>``: pair names repeat across folders cut with other seeds."""
    return f"{record.path.parent.name}.{record.name}"


def copy_pair(record: data.PairRecord, out: Path) -> None:
    """Copies one pair's packed files into ``out/<packed name>``."""
    for f in PAIR_FILES:
        dst = out / packed_name(record) / f
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(record.path / f, dst)


def round_robin(records: list[data.PairRecord]) -> list[data.PairRecord]:
    """Pairs ordered scene by scene in turns: the first of every scene, then the second, …"""
    by_scene: dict[str, list[data.PairRecord]] = defaultdict(list)
    for r in records:
        by_scene[r.scene].append(r)
    queues = [by_scene[s] for s in sorted(by_scene)]
    order = []
    for i in range(max((len(q) for q in queues), default=0)):
        order.extend(q[i] for q in queues if i < len(q))
    return order


def pack(train_roots: list[Path], val_roots: list[Path], out: Path, max_bytes: int,
         init: Path | None, max_val_pairs: int | None = None) -> dict:
    """Writes the pack (module docs) and returns its ``PACK.json`` document. Raises
    ``ValueError`` when no training pair fits the budget."""
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    used = 0
    if init:
        ckpt = torch.load(init, weights_only=False, map_location="cpu")
        ckpt.pop("optimiser", None)
        torch.save(ckpt, out / "init.pt")
        used += (out / "init.pt").stat().st_size
    doc: dict = {"max_bytes": max_bytes, "init": str(init) if init else None, "sets": {}}
    for name, roots, budgeted in (("val", val_roots, False), ("train", train_roots, True)):
        records = [r for root in roots for r in data.read_index(root)]
        names, skipped = [], 0
        ordered = round_robin(records)
        if not budgeted and max_val_pairs is not None:
            skipped, ordered = max(0, len(ordered) - max_val_pairs), ordered[:max_val_pairs]
        for r in ordered:
            size = pair_bytes(r)
            if budgeted and used + size > max_bytes:
                skipped += 1
                continue
            copy_pair(r, out / name)
            names.append(packed_name(r))
            used += size
        (out / name).mkdir(exist_ok=True)
        (out / name / "index.json").write_text(json.dumps(names))
        scenes: dict[str, int] = defaultdict(int)
        kept = set(names)
        for r in records:
            if packed_name(r) in kept:
                scenes[r.scene] += 1
        doc["sets"][name] = {"roots": [str(r) for r in roots], "pairs": len(names),
                             "left_out": skipped, "scenes": dict(sorted(scenes.items()))}
    if not doc["sets"]["train"]["pairs"]:
        raise ValueError(f"no training pair fits in {max_bytes} bytes after the validation pairs "
                         f"and the initial weights")
    doc["bytes"] = used
    (out / "PACK.json").write_text(json.dumps(doc, indent=2))
    return doc


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--data", nargs="+", type=Path, required=True, help="training pair folders")
    p.add_argument("--val", nargs="*", type=Path, default=[], help="validation pair folders")
    p.add_argument("--init", type=Path, help="checkpoint to start from (packed as init.pt)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--max-mib", type=float, default=40.0,
                   help="size limit of the whole pack (64 MiB with the repository, which is "
                   "about 21 MiB, travel together)")
    p.add_argument("--max-val-pairs", type=int, help="validation pairs kept (round-robin)")
    args = p.parse_args(argv)
    try:
        doc = pack(args.data, args.val, args.out, int(args.max_mib * 2**20), args.init,
                   args.max_val_pairs)
    except ValueError as e:
        raise SystemExit(str(e)) from e
    print(json.dumps({k: doc[k] for k in ("bytes", "sets")}, indent=1))


if __name__ == "__main__":
    main()
