#!/usr/bin/env bash
# How the shipped `tabletop` set (tapjax/assets/pretrained/tabletop) was assembled: the four models
# of the ba65d07 GPU run as they ship (float16 exports), the verifier of simulated progress labels
# trained on the CPU (runs/sim_c: see the note below), the model card's closed-loop table from
# results/main_table.json. Re-running it rewrites the set byte for byte from the same inputs.
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
SIM=${SIM:-runs/sim_c}  # the verifier-sim training run (train.verifier --labels sim --out runs/sim_c)
src=runs/ship-src
rm -rf "$src" && mkdir -p "$src"
cp tapjax/assets/pretrained/tabletop/{policy-flow,policy-token,vae,verifier}.npz "$src/"
cp -r "$SIM" "$src/verifier-sim"
.venv/bin/python -m train.ship "$src" --training results/gpu_h100_ba65d07/shipped_training.json --results results \
  --commit ba65d07 --device "one NVIDIA H100 80GB HBM3 (device tool)" \
  --command 'COMMIT=ba65d07 TRAIN_FLAGS="--closed-loop True" bash scripts/gpu.sh collect policy-flow; bash scripts/gpu.sh vae verifier' \
  --note "policy-token is the previous set's (commit 1868355, trained on DART noise on every step): the ba65d07 run's token training was cut by the device call's time limit. The flow policy's checkpoint was exported to float16 by the next call, on the same machine." \
  "verifier-sim (the verifier of simulated progress labels) was trained on this project's 2-core CPU (C MuJoCo): labels by \`python -m train.sim_labels --out runs/default/sim_labels.npz --task-states 1024 --chain-states 1024 --batch 64\` (the shipped flow policy and VAE; 1525 of 2048 visited states kept, 13 candidates each) with the code of commit 8970a3e; the demonstrations re-collected by \`python -m train.collect --out runs/default/demos --episodes-per-task 200 --chains 1000 --dart 0.5\` (9080 episodes); then \`python -m train.verifier default --data runs/default/demos --labels sim --sim-labels runs/default/sim_labels.npz --init-from tabletop --optim.steps 2000 --optim.lr 1e-4 --optim.warmup-steps 100 --optim.steps-per-call 100 --optim.eval-every 500 --optim.checkpoint-every 1000 --sim-rank-weight 0.2 --out runs/sim_c\` at commit 076b266 (starting from the shipped demonstration verifier)." \
  "The closed-loop table: \`python3 -m eval.experiments default --models tabletop --policies flow --verifiers demo sim --only main_table --tune-chains 192 --thresholds 0.0 0.04 0.08\` on one NVIDIA H200 (device tool) at commit fce5b69, the held-out rows in a second process with \`--main-splits eval --tuning-from\` the first's table (results/gpu_h200_fce5b69/)."
