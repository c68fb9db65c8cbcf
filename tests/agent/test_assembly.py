"""Building a run's collaborators from its configuration: lazy imports, wrappers, and their errors."""

from __future__ import annotations

import pytest
from fakes import TinyEncoder

from hsgon_local.agent.assembly import make_backend
from hsgon_local.config.run_config import ConfigError, make_run_config
from hsgon_local.models.files import ModelFileProblem, resolve_model
from hsgon_local.perception.lvlm_cache import InstanceCachedLVLM
from hsgon_local.ranking.rankers import FallbackRanker, SemanticRanker
from hsgon_local.types.errors import UserError


def test_local_profile_with_the_semantic_ranker_is_all_oracle() -> None:
    backend = make_backend(make_run_config("local"), text_encoder=TinyEncoder())
    assert backend.describe() == {"profile": "local", "perception": "oracle", "detector": "oracle-detector",
                                  "lvlm": "oracle-lvlm", "segmenter": "oracle-segmenter", "text_encoder": "minilm",
                                  "ranker": "semantic"}
    assert isinstance(backend.ranker, SemanticRanker)
    assert not isinstance(backend.perception.lvlm, InstanceCachedLVLM)  # the oracle needs no answer cache


def test_local_llm_ranker_resolves_smollm2_through_the_registry_lazily() -> None:
    pytest.importorskip("llama_cpp")
    backend = make_backend(make_run_config("local", "llm"), text_encoder=TinyEncoder())
    assert isinstance(backend.ranker, FallbackRanker) and backend.ranker.name == "llm"
    config = backend.ranker.primary.config
    assert config.model_path.endswith("SmolLM2-135M-Instruct.Q4_1.gguf") and config.prefix_cache == "static+longest"
    assert backend.describe()["ranker"] == "llm (smollm2-135m-instruct-q4_1)"


@pytest.mark.parametrize(
    ("backend", "ranker", "perception", "message"),
    [
        ("cloud", "semantic", "oracle", "unknown backend 'cloud'"),
        ("local", "psychic", "oracle", "'psychic' is not served"),
        ("local", "semantic", "xray", "unknown preset 'xray'"),
        ("openai", "likelihood", "oracle", "not served by the openai backend"),
    ],
)
def test_bad_choices_name_the_thing_and_the_options(backend: str, ranker: str, perception: str, message: str) -> None:
    with pytest.raises(UserError, match=message):
        make_run_config(backend, ranker, perception)


def test_model_files_take_paths_and_registry_names_and_check_them(tmp_path) -> None:
    gguf = tmp_path / "m.gguf"
    gguf.write_bytes(b"GGUF" + bytes(2000))
    assert resolve_model(str(gguf), "llm", "--llm-model") == gguf
    cases = {
        "missing.gguf": ("does not exist", None),
        "empty.gguf": ("is empty", b""),
        "random.gguf": ("is not a GGUF file", b"\x00\x01random bytes" * 200),
        "short.gguf": ("truncated", b"GGUF" + bytes(20)),
    }
    for name, (words, content) in cases.items():
        path = tmp_path / name
        if content is not None:
            path.write_bytes(content)
        with pytest.raises(ModelFileProblem, match=words):
            resolve_model(str(path), "llm", "--llm-model")
    with pytest.raises(ModelFileProblem, match="is a directory"):
        resolve_model(str(tmp_path) + "/", "llm", "--llm-model")
    with pytest.raises(ModelFileProblem, match="not a model in the registry"):
        resolve_model("no-such-model", "llm", "--llm-model")


def test_openai_profile_builds_without_a_key_until_it_is_used(monkeypatch) -> None:
    pytest.importorskip("openai")
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    config = make_run_config("openai", "llm", "oracle-boxes", base_url="http://127.0.0.1:9/v1")
    backend = make_backend(config, text_encoder=TinyEncoder())
    assert backend.describe()["lvlm"] == "openai-lvlm (gpt-4o)" and backend.describe()["ranker"] == "llm (gpt-4o)"
    assert isinstance(backend.perception.lvlm, InstanceCachedLVLM)  # any model LVLM gets the shared cache


def test_options_must_be_used_by_the_run() -> None:
    with pytest.raises(ConfigError, match="--llm-model is not used"):
        make_run_config("local", "semantic", llm_model="x.gguf")
    with pytest.raises(ConfigError, match="unknown option 'llm_modle'"):
        make_run_config("local", "llm", llm_modle="x.gguf")
    with pytest.raises(ConfigError, match="--base-url must be an http"):
        make_backend(make_run_config("openai", "llm", base_url="ftp://user:secret@host/v1"), text_encoder=TinyEncoder())


def test_model_folders_are_accepted_and_digested(tmp_path) -> None:
    from hsgon_local.models.files import folder_sha256

    folder = tmp_path / "blip"
    folder.mkdir()
    (folder / "config.json").write_text("{}")
    (folder / "model.safetensors").write_bytes(b"weights")
    assert resolve_model(str(folder) + "/", "text_encoder", "--blip-model") == folder
    before = folder_sha256(folder)
    (folder / "model.safetensors").write_bytes(b"other weights")
    assert folder_sha256(folder) != before
    with pytest.raises(ModelFileProblem, match="is a directory"):
        resolve_model(str(tmp_path) + "/", "text_encoder", "--blip-model")  # no config: not a model folder


# ---------------------------------------------------------------- capabilities wired through Protocols


def test_model_backed_configs_are_exactly_the_model_adapters() -> None:
    from hsgon_local.config.adapter_registry import load_all_adapter_configs
    from hsgon_local.types.interfaces import ModelBacked

    backed = sorted(name for name, cls in load_all_adapter_configs().items() if isinstance(cls(), ModelBacked))
    assert backed == ["blip-image", "blip-text", "langsam", "llamacpp-cooccurrence", "llamacpp-lgx", "llamacpp-likelihood",
                      "llamacpp-llm", "llamacpp-vlm", "openai-llm", "openai-lvlm", "openclip-image", "openclip-text"]
    assert make_run_config("openai", "llm").ranker.model_name() == "gpt-4o"
    assert make_run_config("local", "llm").ranker.model_name() == "smollm2-135m-instruct-q4_1"


def test_the_support_namer_hands_its_fitted_surfaces_to_the_depth_plane_segmenter() -> None:
    from hsgon_local.adapters.depth.depth_plane import DepthPlaneSegmenter
    from hsgon_local.adapters.depth.support import SupportWorkspaceNamer

    from hsgon_local.agent.assembly import share_fitted_surfaces
    from hsgon_local.agent.hsgon_agent import Perception
    from hsgon_local.types.interfaces import SurfaceConsumer, SurfaceSource

    namer, own = SupportWorkspaceNamer(), SupportWorkspaceNamer()
    assert isinstance(namer, SurfaceSource) and isinstance(DepthPlaneSegmenter(), SurfaceConsumer)
    segmenter = DepthPlaneSegmenter(surfaces=own)
    share_fitted_surfaces(Perception(object(), namer, segmenter))  # type: ignore[arg-type]
    assert segmenter.surfaces is namer  # the run's own namer: each frame is fitted once
    plain = DepthPlaneSegmenter()  # built without fitted surfaces: it stays without
    share_fitted_surfaces(Perception(object(), namer, plain))  # type: ignore[arg-type]
    assert plain.surfaces is None
    other = DepthPlaneSegmenter(surfaces=own)  # an LVLM that fits nothing leaves the segmenter its own source
    share_fitted_surfaces(Perception(object(), TinyEncoder(), other))  # type: ignore[arg-type]
    assert other.surfaces is own


def test_the_local_models_preset_shares_one_support_namer() -> None:
    pytest.importorskip("onnxruntime")
    try:
        resolve_model("centernet-coco80", "detector", "--detector-model", "onnx")
    except (ModelFileProblem, UserError) as exc:
        pytest.skip(f"CenterNet weights absent: {exc}")
    backend = make_backend(make_run_config("local", "semantic", "models"), text_encoder=TinyEncoder())
    assert backend.perception.segmenter.surfaces is backend.perception.lvlm
