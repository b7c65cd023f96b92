"""The pooled row of README.md from the three seeds' diagnosis.json (run from the repo root:
python results/diagnosis_cpu_2cba85f/pool.py). Success and kept fractions: means weighted by states
(equal here); Spearman: weighted by the states with varied outcomes."""
import json
import pathlib

here = pathlib.Path(__file__).parent
ds = [json.loads((here / f"seed{s}" / "diagnosis.json").read_text()) for s in (0, 1, 2)]
n = sum(d["states"] for d in ds)
print("states", n, "success %:", {k: round(100 * sum(d["success"][k] * d["states"] for d in ds) / n, 1) for k in ds[0]["success"]})
v = sum(d["states_with_varied_outcomes"] for d in ds)
print("varied", v, "spearman", round(sum(d["spearman_score_vs_success"] * d["states_with_varied_outcomes"] for d in ds) / v, 3))
for f in ("score_std_within_state", "score_std_between_states"):
    print(f, round(sum(d[f] * d["states"] for d in ds) / n, 4))
for f in ("kept_fraction", "none_kept"):
    print(f, {t: round(100 * sum(d[f][t] * d["states"] for d in ds) / n, 1) for t in ds[0][f]})
