#!/usr/bin/env bash
# sample_and_select's latency at two commits on this machine: eval.bench's sample_and_select and
# batch sections (preset tiny) run at each commit in turn, ROUNDS times (default 3), so that slow
# drift of the machine hits both alike; writes <out>/<commit>/r<round>.json and <out>/compare.{md,json}
# (per measurement: the median over rounds of each run's median, and new / old).
# It runs on the default JAX device (a GPU where there is one; JAX_PLATFORMS=cpu for the CPU).
#
#   bash scripts/bench_commits.sh e759692 HEAD results/bench_edges_cpu_<commit>
set -euo pipefail
[ $# -eq 3 ] || { echo "usage: bash scripts/bench_commits.sh OLD NEW OUT" >&2; exit 2; }
root=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
source "$root/scripts/setup.sh"
old=$(git -C "$root" rev-parse --short "$1")
new=$(git -C "$root" rev-parse --short "$2")
out=$(mkdir -p "$3" && cd "$3" && pwd)
rounds=${ROUNDS:-3}
trees=$(mktemp -d)
trap 'git -C "$root" worktree remove --force "$trees/$old" 2>/dev/null; git -C "$root" worktree remove --force "$trees/$new" 2>/dev/null; rm -rf "$trees"' EXIT
for c in "$old" "$new"; do
  git -C "$root" worktree add -q --detach "$trees/$c" "$c"
done
for r in $(seq 1 "$rounds"); do
  for c in "$old" "$new"; do
    # Each commit's own code: the working directory comes first on the import path.
    mkdir -p "$out/$c"
    (cd "$trees/$c" && "$root/.venv/bin/python" -c "import tapjax, sys; assert tapjax.__file__.startswith(sys.argv[1]), tapjax.__file__" "$trees/$c" \
      && "$root/.venv/bin/python" -m eval.bench --only sample_and_select batch --out "$out/$c" --name "r$r" > "$out/$c/r$r.log" 2>&1 \
      || { echo "bench at $c failed (see $out/$c/r$r.log)" >&2; exit 1; })
    echo "round $r at $c done"
  done
done
"$root/.venv/bin/python" - "$out" "$old" "$new" "$rounds" "$3" <<'EOF'
import json, pathlib, platform, statistics, sys

out, old, new, rounds, given = pathlib.Path(sys.argv[1]), sys.argv[2], sys.argv[3], int(sys.argv[4]), sys.argv[5]


def flat(d, prefix=""):
    for k, v in d.items():
        if isinstance(v, dict):
            yield from flat(v, f"{prefix}{k}/")
        elif k.endswith("ms") and isinstance(v, (int, float)):
            yield f"{prefix}{k}", v


def medians(c):
    runs = [dict(flat({s: json.loads((out / c / f"r{r}.json").read_text())[s]
                       for s in ("sample_and_select", "batch_scaling")})) for r in range(1, rounds + 1)]
    return {k: statistics.median(run[k] for run in runs) for k in runs[0]}, runs


(mo, ro), (mn, rn) = medians(old), medians(new)
device = json.loads((out / new / "r1.json").read_text())["device"]
res = {"old": old, "new": new, "rounds": rounds, "device": device, "machine": platform.processor() or platform.machine(),
       "median_ms": {k: {"old": mo[k], "new": mn[k], "new_over_old": mn[k] / mo[k]} for k in mo if k in mn},
       "runs_ms": {"old": ro, "new": rn}}
(out / "compare.json").write_text(json.dumps(res, indent=2))
lines = [f"# sample_and_select at {old} vs {new} ({device}, {rounds} alternating rounds, preset tiny)", "",
         "Median over rounds of each run's median (ms). Command: "
         f"`bash scripts/bench_commits.sh {old} {new} {given}`", "",
         "| measurement | " + old + " | " + new + " | new / old | runs at " + old + " | runs at " + new + " |",
         "|---|---|---|---|---|---|"]
for k, v in res["median_ms"].items():
    a = ", ".join(f"{r[k]:.1f}" for r in ro)
    b = ", ".join(f"{r[k]:.1f}" for r in rn)
    lines.append(f"| {k} | {v['old']:.1f} | {v['new']:.1f} | {v['new_over_old']:.3f} | {a} | {b} |")
(out / "compare.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
EOF
