"""One toy run per line of arguments: key=value pairs of ToyRunConfig (plus time_distribution / loss_weighting).
Appends a row to --out (CSV). Example:
    python docs/recipe_runs/toy_run.py --out toy.csv steps=1200 time_distribution=logsnr seed=0
"""
import csv
import json
import sys
import time
from dataclasses import fields
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).parent))
import patch  # noqa: E402

from torchrl_cdp.toy import ToyRunConfig, train_toy  # noqa: E402


def main():
    args = sys.argv[1:]
    out = Path(args[args.index("--out") + 1])
    kv = dict(a.split("=", 1) for a in args if "=" in a)
    types = {f.name: f.type for f in fields(ToyRunConfig)}
    cfg = {}
    for k, v in kv.items():
        t = types[k]
        cfg[k] = int(v) if t in ("int", int) else float(v) if t in ("float", float) else v
    patch.apply(cfg.get("time_distribution", "uniform"), cfg.get("loss_weighting", "none"))
    torch.set_num_threads(1)
    start = time.time()
    res = train_toy(ToyRunConfig(**cfg))
    row = {"setting": " ".join(f"{k}={v}" for k, v in kv.items()),
           **{k: round(float(v), 4) for k, v in res.metrics.items()}, "wall_s": round(time.time() - start, 1)}
    if res.history:  # convergence curve of this run, one JSON line per run
        with open(out.with_suffix(".history.jsonl"), "a") as f:
            f.write(json.dumps({"setting": row["setting"], "history": res.history}) + "\n")
    new = not out.exists()
    with open(out, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row), extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow(row)
    print(row["setting"], "spread", row["within_mode_spread"], "share", row["min_mode_share"],
          "centre", row["centre_error"], "cov", row["coverage_error"], "dist", row["distance"], "wall", row["wall_s"])


if __name__ == "__main__":
    main()
