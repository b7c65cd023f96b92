"""Instructions as sentence embeddings: the JAX MiniLM against sentence-transformers' own vectors,
the shipped table against the encoder, the suite's paraphrase splits, and the clear errors."""

import numpy as np
import pytest

from tapjax import language
from tapjax.envs import language as suite_language


def _encoder():
    from tapjax.language import minilm

    try:
        return minilm.default_encoder()
    except (ImportError, FileNotFoundError) as e:  # the weights come with the test extra (scripts/setup.sh)
        pytest.skip(f"MiniLM weights or packages not installed: {e}")


def test_jax_minilm_equals_sentence_transformers_reference():
    """tests/fixtures/minilm_reference.npz holds sentence-transformers' vectors for six sentences
    (scripts/make_minilm_reference.py); ours must match to float32 rounding (cos > 0.99999)."""
    ref = np.load("tests/fixtures/minilm_reference.npz")
    v = _encoder()(list(ref["sentences"]))
    np.testing.assert_allclose(v, ref["vectors"], atol=2e-5)
    assert np.all(np.sum(v * ref["vectors"], 1) > 0.99999)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, atol=1e-5)


def test_tokenizer_truncates_at_the_models_limit_and_pads_to_the_longest_text():
    """Whatever tokenizers version is installed (0.x configures the tokenizer, 1.0 compiles it):
    [CLS] ... [SEP] ids, a text past 256 tokens cut to 256 ending in [SEP], the rest padded with
    0 under a False mask."""
    from tapjax.language import minilm

    ids, mask = _encoder().tokenize(["open the drawer", "block " * 400])
    assert ids.shape == mask.shape == (2, minilm.MAX_TOKENS)
    assert mask[0].sum() == 5 and mask[1].all()  # [CLS] open the drawer [SEP]
    cls, sep = ids[0, 0], ids[0, 4]
    assert (cls, sep) == (101, 102) and ids[1, 0] == cls and ids[1, -1] == sep
    assert np.all(ids[0, 5:] == 0) and not mask[0, 5:].any()


def test_shipped_table_is_the_encoder_on_every_suite_instruction():
    texts = suite_language.all_instructions()
    table = language.embed(texts, use_model=False)
    np.testing.assert_allclose(table, _encoder()(texts), atol=2e-5)
    assert set(language.table()) == {language.normalize(t) for t in texts}


def test_held_out_paraphrases_are_never_training_ones():
    train = {language.normalize(t) for p in suite_language.paraphrases("train") for t in p}
    held = [language.normalize(t) for p in suite_language.paraphrases("eval") for t in p]
    assert len(held) == 21 and not set(held) & train
    assert all(len(p) >= 8 for p in suite_language.paraphrases("train"))


def test_embed_normalises_case_and_spacing_and_names_unknown_instructions():
    a = language.embed(["Lift  the red block", "lift the red block"], use_model=False)
    np.testing.assert_array_equal(a[0], a[1])
    assert a.shape == (2, 384) and a.dtype == np.float32
    with pytest.raises(ValueError, match="'fly to the moon' is not in the shipped"):
        language.embed(["fly to the moon"], use_model=False)
    with pytest.raises(ValueError, match="non-empty"):
        language.embed(["  "])
    with pytest.raises(ValueError, match="one string"):
        language.embed("lift the red block")
    with pytest.raises(ValueError, match="unknown instruction encoder 'bert-huge'"):
        language.embed(["lift the red block"], encoder="bert-huge")


def test_unknown_instruction_is_embedded_by_the_encoder_when_installed():
    enc = _encoder()
    v = language.embed(["wipe the table clean"])
    np.testing.assert_allclose(v, enc(["wipe the table clean"]), atol=1e-6)


def test_missing_encoder_is_named_with_how_to_install(monkeypatch, tmp_path):
    from tapjax.language import minilm

    monkeypatch.setenv("TAPJAX_MINILM", str(tmp_path / "nope.zip"))
    minilm.default_encoder.cache_clear()
    try:
        with pytest.raises(ValueError, match=r"not in the shipped .* encoder is not available.*TAPJAX_MINILM"):
            language.embed(["wipe the table clean"])
    finally:
        minilm.default_encoder.cache_clear()
