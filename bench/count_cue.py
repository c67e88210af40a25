"""How much a frame's change label can be guessed from the number of crossings in its prior, without any image.

A deleted crossing is one of the stale map's crossings, so a frame whose prior holds more of them is more likely to
hold the deleted one; an inserted crossing is missing from the prior, so a frame with fewer is more likely to miss
one. This prints, per split of a demo folder's pairs, the share of frames with each change by prior crossing count,
and the balanced accuracy (the frame-level mAcc of strategies (a) and (c)) of the best count threshold chosen on
train and applied to val and test: the part of a no-image model's score that the count alone can give.

    python bench/count_cue.py DEMO_FOLDER
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from exelmap.data.change import Change
from exelmap.data.dataset import PairsDataset
from exelmap.data.elements import PED_CROSSING
from exelmap.data.schema import has_change

CHANGES = (Change.INSERTED, Change.DELETED)


def frame_counts(pairs: Path) -> tuple[np.ndarray, dict[Change, np.ndarray]]:
    """`(F,)` prior crossings per frame and, per change, `(F,)` whether the frame has one."""
    dataset = PairsDataset(pairs)
    counts, labels = [], {c: [] for c in CHANGES}
    for log_id in dataset.log_ids():
        table = dataset.frames(log_id, ["prior", *(has_change(c) for c in CHANGES)]).to_pydict()
        counts += [sum(e["kind"] == PED_CROSSING for e in prior) for prior in table["prior"]]
        for c in CHANGES:
            labels[c] += table[has_change(c)]
    return np.asarray(counts), {c: np.asarray(v, dtype=bool) for c, v in labels.items()}


def balanced_accuracy(flag: np.ndarray, truth: np.ndarray) -> float:
    return 0.5 * (float(flag[truth].mean()) + float((~flag[~truth]).mean()))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("demo", type=Path, help="an `exelmap demo` output folder (its pairs/ are read)")
    args = parser.parse_args()
    data = {s: frame_counts(args.demo / "pairs" / s) for s in ("train", "val", "test")}
    for split, (counts, labels) in data.items():
        shares = []
        for k in np.unique(counts):
            at = counts == k
            rates = " ".join(f"{c.noun} {labels[c][at].mean():.2f}" for c in CHANGES)
            shares.append(f"{k}: {at.sum()} frames, {rates}")
        print(f"{split}: " + "; ".join(shares))
    counts, labels = data["train"]
    for change, more in ((Change.DELETED, True), (Change.INSERTED, False)):

        def rule(c: np.ndarray, k: int, more: bool = more) -> np.ndarray:
            return c >= k if more else c <= k

        best = max(range(int(counts.max()) + 1), key=lambda k: balanced_accuracy(rule(counts, k), labels[change]))
        scores = {s: balanced_accuracy(rule(c, best), lab[change]) for s, (c, lab) in data.items()}
        sign = ">=" if more else "<="
        print(
            f"{change.noun}: flag a frame with {sign} {best} prior crossings: balanced accuracy "
            + ", ".join(f"{s} {100 * v:.1f}" for s, v in scores.items())
        )


if __name__ == "__main__":
    main()
