"""Write a copy of a two-series manifest with its series swapped, so protocols that query "the other
series" query series 1: the data thresholds are chosen on (issue 15's pitch step), series 2 stays held out.

    python bench/series1_manifest.py --out /tmp/s1/pointing04
    activeface eval --manifest /tmp/s1/pointing04/manifest.csv --protocol g ...

The copy's folder links each identity folder of the original, so image keys (paths relative to the
dataset folder) and therefore the shared analysis cache entries are the same as the original's.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

from clients.datasets import dataset_root


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--dataset", default="pointing04", help="dataset folder under $ACTIVEFACE_DATASETS")
    parser.add_argument("--out", type=Path, required=True, help="folder to write (named like the dataset)")
    parser.add_argument("--swap", default="1,2", help="the two series to swap (default 1,2)")
    args = parser.parse_args()
    a, b = args.swap.split(",")
    source = dataset_root() / args.dataset
    if args.out.name != args.dataset:
        parser.error(f"--out must end in {args.dataset!r}: the cache files are named after the folder")
    args.out.mkdir(parents=True, exist_ok=True)
    with (source / "manifest.csv").open(newline="", encoding="utf-8") as handle:
        reader = csv.DictReader(handle)
        fields = list(reader.fieldnames or ())
        rows = list(reader)
    for folder in sorted({Path(r["path"]).parts[0] for r in rows if not Path(r["path"]).is_absolute()}):
        link = args.out / folder
        if not link.exists():
            link.symlink_to(source / folder, target_is_directory=True)
    with (args.out / "manifest.csv").open("w", newline="", encoding="utf-8") as handle:
        writer = csv.DictWriter(handle, fieldnames=fields)
        writer.writeheader()
        for row in rows:
            row["series"] = {a: b, b: a}.get(row["series"], row["series"])
            writer.writerow(row)
    print(f"wrote {args.out / 'manifest.csv'}: {len(rows)} rows, series {a} <-> {b}")


if __name__ == "__main__":
    main()
