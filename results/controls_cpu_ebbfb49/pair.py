"""The paired comparisons of README.md from the committed demo.json files (run from the repo root:
python results/controls_cpu_ebbfb49/pair.py)."""
import json
import pathlib

import numpy as np

from eval import stats

here = pathlib.Path(__file__).parent
top, low = (json.loads((here / a / "demo.json").read_text())["completed"] for a in ("top_scored", "lowest_scored"))
big = json.loads((here.parent / "seen1000_cpu_ebbfb49" / "demo.json").read_text())["completed"]
n = len(top["base"])
assert top["base"] == low["base"] == big["base"][:n], "the base arms must be the same chains with the same keys"
thr0 = np.array(big["tapsampling"][:n])
print("top vs lowest:", stats.paired_gain(np.array(low["tapsampling"]), np.array(top["tapsampling"])))
print("threshold 0.0 (chains 0-%d of the 1000-chain run):" % (n - 1), stats.chain_stats(thr0))
print("threshold 0.0 vs base:", stats.paired_gain(np.array(top["base"]), thr0))
print("threshold 0.0 vs top-scored:", stats.paired_gain(np.array(top["tapsampling"]), thr0))
