"""Labels TapSampling's candidates by their measured effect on task progress, in simulation.

    python -m train.sim_labels --models tabletop --out runs/sim_labels.npz --task-states 1024 --chain-states 1024
    python -m train.sim_labels --models runs/default --policy flow --out runs/default/sim_labels.npz

States come from the base policy's closed-loop rollouts on training tasks and training chains
(never the evaluation chains). The library side is `tapjax.training.sim_labels`; the label itself
is `tapjax.envs.progress_labels`. The file feeds `python -m train.verifier <preset> --labels sim`.
"""

from tapjax import cli
from tapjax.training.sim_labels import SimLabelConfig, generate

if __name__ == "__main__":
    out = cli.main(generate, SimLabelConfig)
    h = out["header"]
    lab = out["labels"]
    print(f"{h['states_kept']} of {h['states_visited']} states kept, {lab.shape[1]} candidates each "
          f"({', '.join(h['sources'])}); label mean {lab.mean():+.3f}, expert chunk {lab[:, -1].mean():+.3f}, "
          f"{h['wall_s']:.0f} s on {h['device']}; wrote {h['config']['out']}")
