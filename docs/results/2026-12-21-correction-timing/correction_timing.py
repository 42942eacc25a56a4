"""How soon the demonstrator moves towards the loop in fine alignment, by in-plane offset.

For every training frame whose 10-step chunk is all fine alignment: the needle's
in-plane offset from the loop in {C} (the episodes' ground truth), and the component
towards the loop of the demonstrated cumulative move after 1, 2, 4 and 10 steps. Prints
the share of frames that moved more than 0.5 um towards it, and the median and mean of
that move: the optima of an L1 and of an L2 loss.

    python correction_timing.py DEMOS_DIR [--val-episodes 5]
"""

import argparse
import json
from pathlib import Path

import numpy as np

from microhook.data.dataset import DatasetConfig, EpisodeDataset
from microhook.data.targets import Stage
from microhook.evaluate.openloop import Demonstrations

BINS_UM = [(0, 2), (2, 4), (4, 8), (8, 16), (16, None)]
STEPS = (1, 2, 4, 10)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("demos", type=Path)
    parser.add_argument("--val-episodes", type=int, default=5)
    args = parser.parse_args()
    split = EpisodeDataset(args.demos, "train", DatasetConfig(val_episodes=args.val_episodes))
    demos = Demonstrations.from_split(split)
    t = demos.targets
    k = t["actions"].shape[1]
    rows = np.flatnonzero(t["stage"] == Stage.FINE)
    ahead = np.minimum(rows + k - 1, len(t["frame"]) - 1)
    whole = (t["stage"][ahead] == Stage.FINE) & (t["frame"][ahead] == t["frame"][rows] + k - 1)
    rows = rows[whole]
    offsets = demos.offsets(rows)[:, :2]
    size = np.linalg.norm(offsets, axis=1)
    table = []
    for low, high in BINS_UM:
        picked = (size >= low) & (size < (high or np.inf))
        for step in STEPS:
            moves = t["actions"][rows[picked], step - 1, :2]
            towards = (moves * offsets[picked]).sum(axis=1) / size[picked]
            table.append(
                {
                    "offset_um": [low, high],
                    "frames": int(picked.sum()),
                    "steps": step,
                    "moved_share": float(np.mean(towards > 0.5)),
                    "median_um": float(np.median(towards)),
                    "mean_um": float(towards.mean()),
                }
            )
    print(json.dumps({"episodes": len(split.episodes), "frames": len(rows), "table": table}))


if __name__ == "__main__":
    main()
