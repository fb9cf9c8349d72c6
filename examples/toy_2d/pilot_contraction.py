"""One toy run with the recipe's defaults (ToyRunConfig: 3000 steps, lognormal times, lr 1e-2 cosine, batch 512),
printed as one JSON line: the pilot of the contraction study on a converged toy model (docs/results.md).

Usage::

    python examples/toy_2d/pilot_contraction.py TYPE GAMMA SEED BATCH     # BATCH: contraction sub-batch or "none"
    python examples/toy_2d/pilot_contraction.py chain 1 0 32
"""
import json
import sys
import time

import torch

from torchrl_cdp.toy import ToyRunConfig, train_toy

if __name__ == "__main__":
    if len(sys.argv) != 5:
        sys.exit(__doc__)
    torch.set_num_threads(1)
    typ, coef, seed = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
    batch = None if sys.argv[4] == "none" else int(sys.argv[4])
    start = time.time()
    result = train_toy(ToyRunConfig(contraction_type=typ, contraction_coef=coef, seed=seed, contraction_batch_size=batch))
    metrics = {k: round(float(v), 4) for k, v in result.metrics.items()}
    print(json.dumps({"type": typ, "coef": coef, "seed": seed, "batch": batch, "steps": result.config.steps,
                      "wall_s": round(time.time() - start), **metrics}))
