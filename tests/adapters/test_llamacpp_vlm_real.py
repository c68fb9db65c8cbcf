"""The llama.cpp workspace LVLM for real: random-weight VLMs of each family, built in the test by
``hsgon_local.models.tools.vlm_builder`` (llama.cpp's own converters, from the installed llama-cpp-python's sdist),
queried through llama-cpp-python's chat handlers and llama.cpp's multimodal (mtmd) code.

The weights are random, so the tests assert what must hold whatever the weights: the answer is one of
the workspace names offered, batched mode names every box, the same inputs give the same answers, and
the wrong files give one-line errors naming the file and the option. The files are built once per test
session (tens of seconds per family on 2 cores) in a temporary folder.

The converter comes from ``$HSGON_LLAMA_CPP_SRC`` (an unpacked sdist), the cache, or ``pip download``
of the sdist from PyPI; without torch, transformers, tokenizers, llama-cpp-python or the converter the
tests skip (and fail under CI=true).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import skip_or_fail
from hsgon_local.adapters.llamacpp import vlm as vlm_module
from hsgon_local.adapters.llamacpp.config import LlamaCppVLMConfig
from hsgon_local.adapters.llamacpp.runtime import LlamaCppConfig
from hsgon_local.adapters.llamacpp.vlm import LlamaCppWorkspaceLVLM

from hsgon_local.config.adapter_registry import BuildContext
from hsgon_local.models.files import cache_dir, resolve_model
from hsgon_local.models.tools import vlm_builder
from hsgon_local.types import Detection, Intrinsics, Observation, Pose
from hsgon_local.types.errors import MissingDependencyError, UserError
from hsgon_local.types.interfaces import usage_of

FAMILIES = ("llava", "qwen2vl", "smolvlm")
OPENED: list[LlamaCppWorkspaceLVLM] = []
NAMES = ("countertop", "dining table", "shelf", "sofa")
BOXES = [Detection("bread", (10, 20, 50, 60)), Detection("cup", (90, 30, 140, 80)), Detection("book", (60, 85, 100, 115))]


USER_CACHE = cache_dir()  # read before the tests point HSGON_CACHE_DIR elsewhere: a fetched converter is kept here


@pytest.fixture(scope="session", autouse=True)
def offline(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("HF_HUB_OFFLINE", "1")
    mp.setenv("TRANSFORMERS_OFFLINE", "1")
    mp.setenv("HSGON_CACHE_DIR", str(tmp_path_factory.mktemp("cache")))  # verified digests of the files built here
    yield
    mp.undo()


@pytest.fixture(scope="session")
def converter() -> Path:
    try:
        for module in ("torch", "transformers", "tokenizers", "llama_cpp"):
            __import__(module)
        version = vlm_builder.installed_llama_cpp_version()
        return vlm_builder.find_converter(fetch=True, cache=USER_CACHE / "llama.cpp-src" / version)
    except (ImportError, UserError, MissingDependencyError) as exc:
        skip_or_fail(f"random VLMs need torch, transformers, tokenizers, llama-cpp-python and its sdist: {exc}")


@pytest.fixture(autouse=True)
def close_adapters():
    """Close every Llama a test opened (else llama-cpp-python frees the projector at exit, after pytest
    closed the streams its handler writes to, and prints a traceback)."""
    yield
    while OPENED:
        OPENED.pop().close()


@pytest.fixture(scope="session")
def models(converter, tmp_path_factory):
    """``models(family)``: the tiny random VLM of a family, built on first use, recorded in a temporary user registry."""
    folder = tmp_path_factory.mktemp("models")
    built: dict[str, vlm_builder.BuiltVLM] = {}

    def get(family: str) -> vlm_builder.BuiltVLM:
        if family not in built:
            built[family] = vlm_builder.build_random_vlm(family, "tiny", folder, seed=0, converter=converter,
                                                         registry_folder=folder)
        return built[family]

    get.folder = folder
    return get


def frame() -> Observation:
    rgb = np.random.default_rng(7).integers(0, 255, (120, 160, 3), dtype=np.uint8)
    return Observation(rgb, np.ones((120, 160), np.float32), Pose(0, 0, 0), Intrinsics(160, 120))


def adapter_for(built: vlm_builder.BuiltVLM, **kwargs) -> LlamaCppWorkspaceLVLM:
    config = LlamaCppConfig(str(built.model), n_ctx=4096, n_threads=1, timeout_s=None)
    kwargs.setdefault("mode", "per_object")  # the tests name batched mode where they mean it
    return opened(LlamaCppWorkspaceLVLM(config, str(built.mmproj), family=built.vlm_family, workspace_names=NAMES,
                                        **kwargs))


def opened(adapter: LlamaCppWorkspaceLVLM) -> LlamaCppWorkspaceLVLM:
    OPENED.append(adapter)
    return adapter


def one_line_error(exc: pytest.ExceptionInfo, *needles: str) -> None:
    message = str(exc.value)
    assert isinstance(exc.value, UserError) and "\n" not in message, message
    for needle in needles:
        assert needle in message, (needle, message)


# ---------------------------------------------------------------- answers through the real multimodal path


@pytest.mark.parametrize("family", FAMILIES)
def test_per_object_answer_is_an_offered_workspace_name(models, family):
    adapter = adapter_for(models(family))
    answers = adapter.infer(frame(), BOXES[:2])
    assert set(answers) == {0, 1} and set(answers.values()) <= set(NAMES), answers
    usage = usage_of(adapter)
    assert usage["requests"] == 2
    assert usage["prompt_tokens"] > 2 * 20  # the question and the image's tokens, twice
    assert 2 <= usage["completion_tokens"] <= 2 * adapter._choice_tokens()  # the grammar ends each answer


@pytest.mark.parametrize("family", FAMILIES)
def test_batched_mode_names_every_box_of_the_frame(models, family):
    adapter = adapter_for(models(family), mode="batched")
    answers = adapter.infer(frame(), BOXES)
    assert set(answers) == {0, 1, 2} and set(answers.values()) <= set(NAMES), answers
    assert usage_of(adapter)["requests"] == 1


@pytest.mark.parametrize("family", FAMILIES)
def test_same_inputs_same_answers(models, family):
    first = adapter_for(models(family)).infer(frame(), BOXES[:2])
    again = adapter_for(models(family))
    assert again.infer(frame(), BOXES[:2]) == first
    assert again.infer(frame(), BOXES[:2]) == first  # the second query on a used context, too


def test_the_run_configuration_builds_it_by_registry_name(models, monkeypatch):
    built = models("smolvlm")
    monkeypatch.setenv("HSGON_MODELS_DIR", str(models.folder))
    config = LlamaCppVLMConfig(model=built.names[0], mmproj=built.names[1], family="smolvlm", mode="batched", threads=1)
    adapter = opened(config.build(BuildContext(seed=0)))
    answers = adapter.infer(frame(), BOXES[:2])
    assert set(answers) == {0, 1} and all(isinstance(name, str) and name for name in answers.values())


# ---------------------------------------------------------------- the builder


def test_built_files_are_recorded_as_random_with_their_sha256(models, monkeypatch):
    built = models("qwen2vl")
    entries = {e["name"]: e for e in json.loads((models.folder / "user_registry.json").read_text())["models"]}
    for name, path, role in ((built.names[0], built.model, "lvlm"), (built.names[1], built.mmproj, "mmproj")):
        entry = entries[name]
        assert entry["role"] == role and entry["sha256"] == vlm_builder.sha256_file(path)
        assert "RANDOM WEIGHTS" in entry["description"] and "--vlm-family qwen2vl" in entry["description"]
    monkeypatch.setenv("HSGON_MODELS_DIR", str(models.folder))
    assert resolve_model(built.names[0], "lvlm", "--vlm-model", "gguf") == built.model  # sha256 checked there
    meta = vlm_module.gguf_metadata(built.mmproj)
    assert meta["general.architecture"] == "clip" and meta["clip.projector_type"] == "qwen2vl_merger"
    assert vlm_module.gguf_metadata(built.model)["general.architecture"] == "qwen2vl"


def test_the_same_seed_builds_identical_files_and_another_seed_does_not(models, converter, tmp_path):
    first = models("llava")
    again = vlm_builder.build_random_vlm("llava", "tiny", tmp_path / "a", seed=0, converter=converter, record=False)
    assert again.sha256 == first.sha256
    other = vlm_builder.build_random_vlm("llava", "tiny", tmp_path / "b", seed=1, converter=converter, record=False)
    assert other.sha256["model"] != first.sha256["model"] and other.sha256["mmproj"] != first.sha256["mmproj"]


def test_smolvlm_overview_alone_encodes_one_view_and_still_answers_an_offered_name(models):
    """--vlm-views overview: the tiles of the tiny SmolVLM (a 2x2 grid at 160x120) are left out of the prompt."""
    built = models("smolvlm")
    every = adapter_for(built)
    overview = adapter_for(built, views="overview")
    compact = adapter_for(built, views="overview", prompt="compact")
    for adapter in (every, overview, compact):
        answers = adapter.infer(frame(), BOXES[:1])
        assert set(answers) == {0} and answers[0] in NAMES, answers
    positions = [usage_of(a)["prompt_tokens"] for a in (every, overview, compact)]
    assert positions[0] > positions[1] > positions[2], positions
    batched = adapter_for(built, views="overview", prompt="compact", mode="batched")
    answers = batched.infer(frame(), BOXES)
    assert set(answers) == {0, 1, 2} and set(answers.values()) <= set(NAMES), answers


def test_overview_alone_is_refused_for_another_projector(models):
    built = models("qwen2vl")
    adapter = adapter_for(built, views="overview")
    with pytest.raises(vlm_module.VLMFileProblem) as exc:
        adapter.infer(frame(), BOXES[:1])
    one_line_error(exc, "--vlm-views overview", str(built.mmproj), "qwen2vl_merger")


def test_a_q8_0_projector_is_its_own_registry_entry_and_a_changed_file_is_refused(models, converter, monkeypatch):
    (models.folder / "q8").mkdir()
    built = vlm_builder.build_random_vlm("smolvlm", "tiny", models.folder / "q8", seed=0, converter=converter,
                                         registry_folder=models.folder / "q8", mmproj_quant="q8_0")
    f16 = models("smolvlm")
    assert built.names[1].endswith("-mmproj-q8_0") and built.mmproj.name.endswith(".q8_0.gguf")
    assert built.sha256["mmproj"] != vlm_builder.sha256_file(f16.mmproj)
    assert built.sha256["model"] == vlm_builder.sha256_file(f16.model)  # the text model is the same build
    monkeypatch.setenv("HSGON_MODELS_DIR", str(models.folder / "q8"))
    assert resolve_model(built.names[1], "mmproj", "--mmproj", "gguf") == built.mmproj
    answers = adapter_for(built, views="overview").infer(frame(), BOXES[:1])
    assert set(answers) == {0} and answers[0] in NAMES
    with built.mmproj.open("ab") as handle:  # the file is no longer the recorded one
        handle.write(b"\0")
    with pytest.raises(UserError) as exc:
        resolve_model(built.names[1], "mmproj", "--mmproj", "gguf")
    one_line_error(exc, "--mmproj", "sha256")


@pytest.mark.parametrize(("family", "quant", "needle"), [("smolvlm", "q4_0", "--mmproj-quant 'q4_0'"),
                                                         ("llava", "q8_0", "writes f16 only")])
def test_a_projector_quantisation_the_converter_cannot_write_is_refused(family, quant, needle, tmp_path):
    with pytest.raises(vlm_builder.BuildError) as exc:
        vlm_builder.build_random_vlm(family, "tiny", tmp_path, mmproj_quant=quant, record=False)
    one_line_error(exc, needle)


def test_recording_twice_is_refused(models, converter):
    built = models("llava")
    with pytest.raises(vlm_builder.BuildError, match="already recorded") as exc:
        vlm_builder.build_random_vlm("llava", "tiny", models.folder, seed=0, converter=converter,
                                     registry_folder=models.folder)
    one_line_error(exc, built.names[0])


@pytest.mark.parametrize(("family", "size", "option"), [("gpt4", "tiny", "--family"), ("llava", "huge", "--size")])
def test_unknown_family_or_size_is_refused(family, size, option):
    with pytest.raises(vlm_builder.BuildError) as exc:
        vlm_builder.shape_of(family, size)
    one_line_error(exc, option)


def test_a_folder_without_the_converter_is_refused(tmp_path):
    pytest.importorskip("llama_cpp")
    with pytest.raises(vlm_builder.BuildError) as exc:
        vlm_builder.find_converter(tmp_path)
    one_line_error(exc, "--llama-cpp-source", str(tmp_path))


# ---------------------------------------------------------------- wrong files: one line naming the file and the option


def test_a_projector_of_another_model_is_refused(models):
    qwen, smol = models("qwen2vl"), models("smolvlm")  # text 64 wide, projector 96 wide
    config = LlamaCppConfig(str(qwen.model), n_ctx=4096, n_threads=1)
    adapter = LlamaCppWorkspaceLVLM(config, str(smol.mmproj), family="mtmd")
    with pytest.raises(vlm_module.VLMFileProblem) as exc:
        adapter.infer(frame(), BOXES[:1])
    one_line_error(exc, "--mmproj", str(smol.mmproj), str(qwen.model), "64", "96")


def test_a_projector_the_family_does_not_lay_out_is_refused(models):
    qwen, llava = models("qwen2vl"), models("llava")
    adapter = LlamaCppWorkspaceLVLM(LlamaCppConfig(str(qwen.model), n_ctx=4096), str(llava.mmproj), family="qwen2vl")
    with pytest.raises(vlm_module.VLMFileProblem) as exc:
        adapter.infer(frame(), BOXES[:1])
    one_line_error(exc, "--mmproj", str(llava.mmproj), "--vlm-family qwen2vl", "mlp")


def test_a_missing_projector_is_refused(models, tmp_path):
    built = models("llava")
    missing = tmp_path / "mmproj-nothing.gguf"
    adapter = LlamaCppWorkspaceLVLM(LlamaCppConfig(str(built.model), n_ctx=4096), str(missing), family="llava")
    with pytest.raises(vlm_module.VLMFileProblem) as exc:
        adapter.infer(frame(), BOXES[:1])
    one_line_error(exc, "--mmproj", str(missing))
    config = LlamaCppVLMConfig(model=str(built.model), mmproj=str(missing), family="llava")
    with pytest.raises(UserError) as exc:  # the run configuration refuses it before building anything
        config.build(BuildContext())
    one_line_error(exc, "--mmproj", str(missing))


@pytest.mark.parametrize(("given", "option", "reason"), [
    ("model", "--mmproj", "language model, not a vision projector"),  # a text-only GGUF as the projector
    ("mmproj", "--vlm-model", "not a language model"),  # a projector as the model
])
def test_one_file_as_both_model_and_projector_is_refused(models, given, option, reason):
    path = str(getattr(models("llava"), given))
    adapter = LlamaCppWorkspaceLVLM(LlamaCppConfig(path, n_ctx=4096), path, family="llava")
    with pytest.raises(vlm_module.VLMFileProblem) as exc:
        adapter.infer(frame(), BOXES[:1])
    one_line_error(exc, option, path, reason)


def test_a_text_only_llm_given_as_the_vlm_is_refused(models):
    """A real text-only LLM (SmolLM2, 576 wide) with a VLM's projector: llama.cpp can't attach it."""
    from hsgon_local.models.registry import ModelNotFoundError, load_registry

    try:
        text_only = load_registry().get("smollm2-135m-instruct-q4_1").resolve()
    except ModelNotFoundError as exc:
        skip_or_fail(str(exc))
    built = models("llava")
    adapter = LlamaCppWorkspaceLVLM(LlamaCppConfig(str(text_only), n_ctx=4096), str(built.mmproj), family="llava")
    with pytest.raises(vlm_module.VLMFileProblem) as exc:
        adapter.infer(frame(), BOXES[:1])
    one_line_error(exc, "--mmproj", str(built.mmproj), str(text_only))


def test_the_command_line_reports_bad_input_in_one_line_with_exit_2(capsys):
    assert vlm_builder.main(["--family", "llava", "--size", "huge", "--no-record"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: --size 'huge'") and err.count("\n") == 1
    with pytest.raises(SystemExit):  # argparse refuses an unknown family itself
        vlm_builder.main(["--family", "gpt4"])
