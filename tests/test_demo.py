"""The main job (`python -m eval.demo`, what `bash scripts/demo.sh` runs): on the shipped models it
prints and writes a paired base vs + TapSampling table, and says how to get OpenGL when rendering
is impossible; `--from-scratch` trains the tiny preset first and runs on it."""

import json

import numpy as np
import pytest
import tyro

from eval import demo, stats
from tapjax import pretrained


def _check(out, r, chains):
    j = json.loads((out / "demo.json").read_text())
    assert j["chains"] == chains and j["base"]["episodes"] == j["tapsampling"]["episodes"] == chains
    assert j["gain"]["gain"] == pytest.approx(j["tapsampling"]["avg_len"] - j["base"]["avg_len"])
    assert 0 <= j["base"]["avg_len"] <= 5 and len(j["tapsampling"]["success_at"]) == 5
    assert (out / "demo.png").stat().st_size > 0
    md = (out / "demo.md").read_text()
    assert "Gain (paired: same chains, same reset keys)" in md and "+ TapSampling" in md
    assert r["gain"]["episodes"] == chains
    for arm in ("base", "tapsampling"):  # the per-chain lengths, for pooling runs later
        assert len(j["completed"][arm]) == chains and all(v in range(6) for v in j["completed"][arm])
    # the saved lengths are the paired ones, in chain order: they give back the paired gain
    assert stats.paired_gain(np.array(j["completed"]["base"]), np.array(j["completed"]["tapsampling"])) == j["gain"]


@pytest.mark.slow
def test_the_main_job_on_the_shipped_models_says_how_to_get_opengl(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "no-such-backend")  # no renderer: the table must still come
    out = tmp_path / "demo"
    r = demo.run(demo.DemoConfig(chains=2, max_steps=4, out=out, num_samples=4))
    _check(out, r, 2)
    said = capsys.readouterr().out
    assert "apt-get install libosmesa6" in said and "MUJOCO_GL=osmesa" in said
    assert r.get("video") is None and (out / "demo_trace.npz").exists()  # kept for rendering later
    tr = np.load(out / "demo_trace.npz")  # one chain of the TapSampling arm, every decision's scores
    assert 0 <= int(tr["completed"]) <= 5 and tr["scores"].shape[1] == 4 + 4  # (decisions, N + M)
    assert np.all(np.isfinite(tr["scores"][0]))  # the shipped models scored the first decision
    card = pretrained.load("tabletop").meta["verifier"].get("extra", {}).get("tuned_threshold", {})
    assert r["threshold"] == pytest.approx(card.get("flow", 0.08))  # the threshold the shipped set names


@pytest.mark.slow
def test_from_scratch_trains_the_tiny_preset_then_loads_what_it_trained(tmp_path, monkeypatch):
    """--from-scratch runs train.all on the tiny preset (only the stages the job needs), then loads
    the models from that root. The training itself, and the main job on what it trained, run for
    real in tests/test_training.py::test_the_tiny_chain_trains_and_runs_the_main_job."""
    import configs
    from tapjax import checkpoint, policies, vae as vae_lib, verifier as verifier_lib
    from train import all as train_all

    calls = []
    t = configs.get("tiny")

    def fake_train(cfg):  # what train.all leaves behind, as exported files
        calls.append(cfg)
        cfg.root.mkdir(parents=True)
        meta = lambda m: {"model_config": checkpoint.config_to_dict(m.config), "extra": {}}  # noqa: E731
        for name, m in (("policy-flow", policies.init_model(t.policy["flow"], 0)),
                        ("vae", vae_lib.init_model(t.vae, 1)), ("verifier", verifier_lib.init_model(t.verifier, 2))):
            pretrained.export(cfg.root / f"{name}.npz", m, meta(m))
        return {}

    def fake_run(cmd, check):  # the demo runs train.all's own CLI (eval does not import train): parse it as it would
        assert cmd[1:3] == ["-m", "train.all"] and check
        fake_train(tyro.cli(train_all.AllConfig, args=cmd[3:]))

    monkeypatch.setattr(demo.subprocess, "run", fake_run)
    cfg = demo.DemoConfig(from_scratch=True, scratch_root=tmp_path / "tiny", scratch_episodes_per_task=1)
    models, thr = demo._load(cfg)
    (c,) = calls
    assert (c.preset, c.root, c.episodes_per_task) == ("tiny", tmp_path / "tiny", 1)
    assert (c.closed_loop, c.overwrite) == (False, True)
    assert set(c.skip) == {"policy-token"}  # the flow job trains no token policy
    assert set(models.policies) == {"flow"} and models.policies["flow"].config == t.policy["flow"]
    assert thr == 0.08  # no tuned threshold recorded with these models: the paper's
    with pytest.raises(ValueError, match="policy: expected 'flow' or 'token'"):
        demo.run(demo.DemoConfig(policy="diffusion", out=tmp_path))
    with pytest.raises(ValueError, match="chains: expected >= 1"):
        demo.run(demo.DemoConfig(chains=0, out=tmp_path))
    with pytest.raises(ValueError, match="batch: expected >= 1 or None"):
        demo.run(demo.DemoConfig(batch=0, out=tmp_path))
    with pytest.raises(ValueError, match="sign: expected 1 or -1"):
        demo.run(demo.DemoConfig(sign=0.5, out=tmp_path))
