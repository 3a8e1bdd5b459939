"""Write a copy of a two-series manifest with series 1 and 2 swapped (absolute image paths).

    python bench/swap_series.py [--dataset pointing04] OUT/manifest.csv

Every ``activeface eval`` protocol queries "the other series" than the one enrolled from; on the swapped
copy its queries are series-1 images, so a setting can be *chosen* on series-1 queries with the same
harness that *reports* it on series 2 (the project's rule: choose on series 1, report on series 2).
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from evaluation.datasets import dataset_root


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", default="pointing04")
    parser.add_argument("out", type=Path)
    args = parser.parse_args()
    folder = dataset_root() / args.dataset
    with (folder / "manifest.csv").open(newline="", encoding="utf-8") as f:
        rows = list(csv.DictReader(f))
    swap = {"1": "2", "2": "1"}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    with args.out.open("w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        for row in rows:
            writer.writerow(
                {**row, "path": str((folder / row["path"]).resolve()), "series": swap[row["series"]]}
            )
    print(f"wrote {len(rows)} rows to {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
