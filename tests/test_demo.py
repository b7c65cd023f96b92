"""The main job (`python -m eval.demo`, what `bash scripts/demo.sh` runs): on the shipped models it
prints and writes a paired base vs + TapSampling table, and says how to get OpenGL when rendering
is impossible; `--from-scratch` trains the tiny preset first and runs on it."""

import json

import pytest

from eval import demo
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


def test_the_main_job_on_the_shipped_models_says_how_to_get_opengl(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("MUJOCO_GL", "no-such-backend")  # no renderer: the table must still come
    out = tmp_path / "demo"
    r = demo.run(demo.DemoConfig(chains=2, max_steps=4, out=out, num_samples=4))
    _check(out, r, 2)
    said = capsys.readouterr().out
    assert "apt-get install libosmesa6" in said and "MUJOCO_GL=osmesa" in said
    assert r.get("video") is None and (out / "demo_trace.npz").exists()  # kept for rendering later
    card = pretrained.load("tabletop").meta["verifier"].get("extra", {}).get("tuned_threshold", {})
    assert r["threshold"] == pytest.approx(card.get("flow", 0.08))  # the threshold the shipped set names


@pytest.mark.timeout(1200)  # a collection, three trainers and two rollouts compiled on two CPU cores
def test_the_main_job_from_scratch_trains_the_tiny_models(tmp_path):
    out = tmp_path / "demo"
    r = demo.run(demo.DemoConfig(from_scratch=True, scratch_root=tmp_path / "tiny", scratch_episodes_per_task=1,
                                 chains=2, max_steps=4, out=out, video=False, num_samples=4))
    _check(out, r, 2)
    assert "trained from scratch" in r["models"]
    for stage in ("policy-flow", "vae", "verifier"):  # what the flow job runs; the token policy is not trained
        assert (tmp_path / "tiny" / stage / "checkpoints").is_dir()
    assert not (tmp_path / "tiny" / "policy-token").exists()
    with pytest.raises(ValueError, match="policy: expected 'flow' or 'token'"):
        demo.run(demo.DemoConfig(policy="diffusion", out=out))
    with pytest.raises(ValueError, match="chains: expected >= 1"):
        demo.run(demo.DemoConfig(chains=0, out=out))
