"""Backend profiles: role tables built with lazy imports, and their errors."""

from __future__ import annotations

import pytest

from hsgon_local.backends import BackendOptions, make_backend, model_file
from hsgon_local.selection import FallbackRanker, SemanticRanker


class TinyEncoder:
    name = "tiny"

    def encode(self, texts):
        import numpy as np

        return np.eye(len(texts), 4)[: len(texts)]


def test_local_profile_with_the_semantic_ranker_is_all_oracle_and_minilm_free_when_given_an_encoder() -> None:
    backend = make_backend("local", "semantic", "oracle", text_encoder=TinyEncoder())
    assert backend.describe() == {"profile": "local", "detector": "oracle", "lvlm": "oracle", "segmenter": "oracle",
                                  "text_encoder": "tiny", "ranker": "semantic"}
    assert isinstance(backend.ranker, SemanticRanker)


def test_local_llm_ranker_resolves_smollm2_through_the_registry_lazily() -> None:
    pytest.importorskip("llama_cpp")
    backend = make_backend("local", "llm", "oracle", text_encoder=TinyEncoder())
    assert isinstance(backend.ranker, FallbackRanker) and backend.ranker.name == "llm"
    config = backend.ranker.primary.config
    assert config.model_path.endswith("SmolLM2-135M-Instruct.Q4_1.gguf") and config.prefix_cache == "longest"
    assert backend.ranker.primary._handle is None  # no model loaded until the first decision


@pytest.mark.parametrize(
    ("profile", "ranker", "perception", "message"),
    [
        ("cloud", "semantic", "oracle", "unknown backend 'cloud'"),
        ("local", "psychic", "oracle", "unknown ranker 'psychic'"),
        ("local", "semantic", "models", "unknown perception 'models'"),
        ("openai", "likelihood", "oracle", "not available with this backend"),
    ],
)
def test_bad_choices_name_the_thing_and_the_options(profile: str, ranker: str, perception: str, message: str) -> None:
    with pytest.raises(LookupError, match=message):
        make_backend(profile, ranker, perception, text_encoder=TinyEncoder())


def test_model_file_takes_paths_and_registry_names(tmp_path) -> None:
    gguf = tmp_path / "m.gguf"
    gguf.write_bytes(b"GGUF")
    assert model_file(str(gguf), "LLM") == str(gguf)
    with pytest.raises(FileNotFoundError, match="LLM model file .*missing.gguf does not exist"):
        model_file(str(tmp_path / "missing.gguf"), "LLM")
    with pytest.raises(LookupError, match="unknown model"):
        model_file("no-such-model", "LLM")


def test_openai_profile_builds_without_a_key_until_it_is_used(monkeypatch) -> None:
    pytest.importorskip("openai")
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    backend = make_backend("openai", "llm", "oracle-boxes", BackendOptions(base_url="http://127.0.0.1:9/v1"),
                           text_encoder=TinyEncoder())
    assert backend.describe()["lvlm"] == "openai" and backend.describe()["ranker"] == "llm"
