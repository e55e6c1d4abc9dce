"""How often the policy pushes the expert's way at an episode's start.

    .venv/bin/python python/early_signs.py results/ablations/Zf-offline-heldout10.json [more offline.json ...]

For the probes of a `vpdd eval offline` JSON in the first 15 % of an episode
where the expert pushes hard (|a| >= 0.5) along x, y or z, it counts those
whose executed action has the expert's sign (and is not ~0), beside what
always choosing the task's commoner sign among those probes would get: the
scene-blind choice. A policy that reads the scene beats that count where
the sign depends on where the objects are (button-press x, window-open x).
"""

import collections
import json
import sys


def main(paths):
    if not paths:
        raise SystemExit(__doc__)
    for path in paths:
        report = json.load(open(path))
        if "tasks" not in report or not all("probes" in t for t in report["tasks"]):
            raise SystemExit(f"{path}: not a `vpdd eval offline` JSON with probes")
        lines, agree_all, blind_all, n_all = [], 0, 0, 0
        for task in report["tasks"]:
            cells = []
            for d in range(3):
                probes = [p for p in task["probes"] if p["fraction"] < 0.15 and abs(p["expert"][d]) >= 0.5]
                if not probes:
                    continue
                agree = sum((p["executed"][d] > 0) == (p["expert"][d] > 0) and abs(p["executed"][d]) > 0.05 for p in probes)
                blind = max(collections.Counter(p["expert"][d] > 0 for p in probes).values())
                cells.append(f"{'xyz'[d]} {agree}/{len(probes)} (blind {blind})")
                agree_all, blind_all, n_all = agree_all + agree, blind_all + blind, n_all + len(probes)
            lines.append(f"  {task['task']:18s} " + ", ".join(cells))
        print(f"{path}: policy {agree_all}/{n_all}, scene-blind {blind_all}/{n_all}")
        print("\n".join(lines))


if __name__ == "__main__":
    main(sys.argv[1:])
