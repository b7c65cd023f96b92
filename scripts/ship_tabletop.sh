#!/usr/bin/env bash
# How the shipped `tabletop` set (tapjax/assets/pretrained/tabletop) was assembled: the models as they
# ship (float16 exports) with the set's own TRAINING.json, the token policy replaced by the one with
# the DCT tokenizer (results/gpu_20261222/: one H100, 8389f2d) and its trainer's summary; the model
# card's closed-loop tables from results/main_table.json (the flow policy, H200) and
# results/gpu_20261222/token_main (the token policy, H100). Re-running it rewrites the set from the
# same inputs.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
set_dir=tapjax/assets/pretrained/tabletop
src=runs/ship-src
rm -rf "$src" && mkdir -p "$src/policy-token"
cp "$set_dir"/{policy-flow,vae,verifier,verifier-sim}.npz "$src/"
cp results/gpu_20261222/models/policy-token.npz "$src/"
cp results/gpu_20261222/token-dct.summary.json "$src/policy-token/summary.json"
if [ -f "$set_dir/TRAINING.json" ]; then
  cp "$set_dir/TRAINING.json" "$src/"
else
  # The set of defa758 had no TRAINING.json and verifier-sim's run folder (runs/sim_c) was not kept:
  # its summary is the row that set's MODEL_CARD.md printed (4 decimals, wall and steps/s rounded).
  mkdir -p "$src/verifier-sim"
  cat > "$src/verifier-sim/summary.json" <<'JSON'
{"model": "verifier-sim", "train_loss": 0.1103, "val_l1": 0.042, "val_forward_mean": 0.0562,
 "val_reversed_mean": -0.0516, "val_forward_above_reversed": 0.8977, "val_sim_l1": 0.1267,
 "val_sim_rank": 0.1043, "val_sim_top_label": 0.1195, "val_sim_mean_label": 0.0831, "wall_s": 283,
 "steps_per_s": 7.1, "note": "from MODEL_CARD.md of commit defa758 (runs/sim_c/summary.json was not kept)"}
JSON
fi
.venv/bin/python -m train.ship "$src" --training results/gpu_h100_ba65d07/shipped_training.json \
  --results results results/gpu_20261222/token_main \
  --commit ba65d07 --device "one NVIDIA H100 80GB HBM3 (device tool)" \
  --command 'COMMIT=ba65d07 TRAIN_FLAGS="--closed-loop True" bash scripts/gpu.sh collect policy-flow; bash scripts/gpu.sh vae verifier' \
  --note "policy-token uses the DCT tokenizer (all 10 frequencies, scale 10): \`COMMIT=8389f2d timeout 585 bash results/gpu_20261222/token.sh\` on one NVIDIA H100 80GB HBM3 (device tool), trained on the default demonstrations collected in that call (8910 episodes, results/gpu_20261222/collect.training.json); single-task success in its trainer's check (16 episodes per task, \`hi3\`): 72.0% seen, 55.4% held-out. Its chain rows below ran its float32 export (results/gpu_20261222/models/), with the threshold fixed at 0.0 (no tuning run); the set stores it as float16. The flow policy's checkpoint was exported to float16 by the call after ba65d07's, on the same machine." \
  "verifier-sim (the verifier of simulated progress labels) was trained on this project's 2-core CPU (C MuJoCo): labels by \`python -m train.sim_labels --out runs/default/sim_labels.npz --task-states 1024 --chain-states 1024 --batch 64\` (the shipped flow policy and VAE; 1525 of 2048 visited states kept, 13 candidates each) with the code of commit 8970a3e; the demonstrations re-collected by \`python -m train.collect --out runs/default/demos --episodes-per-task 200 --chains 1000 --dart 0.5\` (9080 episodes); then \`python -m train.verifier default --data runs/default/demos --labels sim --sim-labels runs/default/sim_labels.npz --init-from tabletop --optim.steps 2000 --optim.lr 1e-4 --optim.warmup-steps 100 --optim.steps-per-call 100 --optim.eval-every 500 --optim.checkpoint-every 1000 --sim-rank-weight 0.2 --out runs/sim_c\` at commit 076b266 (starting from the shipped demonstration verifier)." \
  "The flow policy's chain table: \`python3 -m eval.experiments default --models tabletop --policies flow --verifiers demo sim --only main_table --tune-chains 192 --thresholds 0.0 0.04 0.08\` on one NVIDIA H200 (device tool) at commit fce5b69, the held-out rows in a second process with \`--main-splits eval --tuning-from\` the first's table (results/gpu_h200_fce5b69/). The token policy's: the command in results/gpu_20261222/README.md (one NVIDIA H100, 8389f2d)."
