"""A pretraining run's P1 validation medians by step, from its ``metrics.jsonl``.

    python tools/val_curves.py out/fold-b-s0/pretrain out/fold-c-s0/pretrain ...

One Markdown row per workdir: P1's validation translation / rotation medians at steps 300, 600, 900 and 1200 (the
lines nearest to them), and the steps of the lowest of each (docs/results.md, "Would early stopping help").
With ``data.holdout_fraction = 0`` the validation queries are the test frames: a diagnostic, never a choice.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def p1_curve(workdir: str) -> dict[int, tuple[float, float]]:
    curve = {}
    with open(Path(workdir) / "metrics.jsonl") as f:
        for line in f:
            rec = json.loads(line)
            if "val" in rec and "P1_t" in rec["val"]:
                curve[int(rec["step"])] = (float(rec["val"]["P1_t"]), float(rec["val"]["P1_r"]))
    if not curve:
        raise SystemExit(f"{workdir}/metrics.jsonl: no P1 validation lines (is it a pretraining workdir?)")
    return curve


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("workdirs", nargs="+")
    ap.add_argument("--steps", default="300,600,900,1200")
    args = ap.parse_args(argv)
    marks = [int(s) for s in args.steps.split(",")]
    print("| run | " + " | ".join(f"step {s}" for s in marks) + " | lowest translation | lowest rotation |")
    print("|---" * (len(marks) + 3) + "|")
    for w in args.workdirs:
        v = p1_curve(w)
        at = [v[min(v, key=lambda s, m=m: abs(s - m))] for m in marks]
        bt, br = min(v, key=lambda s: v[s][0]), min(v, key=lambda s: v[s][1])
        print(f"| {w} | " + " | ".join(f"{t:.3f} m, {r:.1f}°" for t, r in at)
              + f" | step {bt}: {v[bt][0]:.3f} m | step {br}: {v[br][1]:.1f}° |")


if __name__ == "__main__":
    main()
