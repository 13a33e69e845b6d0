"""Grid search of the sampled constant-velocity noise on the ETH/UCY *validation* splits (never test).

    python scripts/tune_sampled_cv.py --data-root ../shared/data/eth_ucy
"""

import argparse
import itertools

import numpy as np

from hstorch import create_model
from hstorch.data import eth_ucy
from hstorch.data.dataset import WindowDataset
from hstorch.eval.runner import evaluate

p = argparse.ArgumentParser()
p.add_argument("--data-root", required=True)
args = p.parse_args()
val = {s: WindowDataset(eth_ucy.load_split(args.data_root, s, "val"), eth_ucy.PROTOCOL) for s in eth_ucy.SCENES}
print("speed_std heading_std  val_minADE20 val_minFDE20 (mean of the five scenes)")
for speed, heading in itertools.product([0.1, 0.2, 0.3, 0.4], [0.1, 0.2, 0.3, 0.4, 0.5]):
    model = create_model("constant-velocity-sampled", speed_std=speed, heading_std=heading)
    r = [evaluate(model, ds, progress=False) for ds in val.values()]
    print(f"{speed:9.1f} {heading:11.1f}  {np.mean([x['min_ade'] for x in r]):12.4f} "
          f"{np.mean([x['min_fde'] for x in r]):12.4f}", flush=True)
