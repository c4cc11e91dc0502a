"""Training curves of a run as one PNG.

    python -m colabsfm_train.plot --run runs/main --out curves.png

Left: training losses (L_s + L_p, L_s, L_p; means over each logging interval) and the
validation losses, against pairs seen. Right: validation IR, FMR, RR (all, SE(3), Sim(3)) in %.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (backend first)


def read_csv(path: Path) -> dict[str, list[float]]:
    """Columns of a run CSV as floats (empty cells as NaN); empty dict if the file is absent."""
    if not path.exists():
        return {}
    with path.open() as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {k: [float(r[k]) if r[k] not in ("", None) else float("nan") for r in rows]
            for k in rows[0]}


def plot(run: Path, out: Path) -> None:
    """Writes the curves of ``run`` (train.csv, val.csv) to ``out``."""
    train, val = read_csv(run / "train.csv"), read_csv(run / "val.csv")
    fig, (ax_loss, ax_metric) = plt.subplots(1, 2, figsize=(12, 4.5))
    if train:
        x = train["pairs_seen"]
        ax_loss.plot(x, train["loss"], label="train L_s + L_p")
        ax_loss.plot(x, train["loss_s"], label="train L_s", alpha=0.7)
        ax_loss.plot(x, train["loss_p"], label="train L_p", alpha=0.7)
    if val:
        x = val["pairs_seen"]
        ax_loss.plot(x, val["loss"], "k--o", ms=3, label="validation L_s + L_p")
        for key, label in (("ir", "IR"), ("fmr", "FMR"), ("rr", "RR"), ("rr_se3", "RR SE(3)"),
                           ("rr_sim3", "RR Sim(3)")):
            ax_metric.plot(x, [100 * v for v in val[key]], "-o", ms=3, label=label)
    ax_loss.set(xlabel="pairs seen", ylabel="loss", title=f"losses ({run.name})")
    ax_metric.set(xlabel="pairs seen", ylabel="%", ylim=(0, 100),
                  title="validation (held-out scenes)")
    for ax in (ax_loss, ax_metric):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out, dpi=120)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--run", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True, help="PNG to write")
    args = p.parse_args(argv)
    plot(args.run, args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
