"""The llama.cpp workspace LVLM, with a FAKE at the llama_cpp.Llama / chat-handler boundary.

These tests check our side only: the messages (question text, the image with the right red boxes),
the grammars (a workspace-name choice by default, free answers with ``workspace_names=None``),
parsing and normalisation, and the query counts (the adapter keeps no answer cache: that is the
core's per-instance wrapper). The real multimodal path, on random-weight GGUFs of each family, is
tests/adapters/test_llamacpp_vlm_real.py. One test here runs the batched grammar for real on the
text-only SmolLM2 (skipped if absent).
"""

from __future__ import annotations

import base64
import io
import json

import numpy as np
import pytest
from conftest import skip_or_fail
from hsgon_local.adapters.llamacpp import runtime
from hsgon_local.adapters.llamacpp import vlm as vlm_module
from hsgon_local.adapters.llamacpp.runtime import LlamaCppConfig, LlamaRuntime
from hsgon_local.adapters.llamacpp.vlm import LlamaCppWorkspaceLVLM
from PIL import Image

from hsgon_local.models.registry import ModelNotFoundError, load_registry
from hsgon_local.ranking import prompts
from hsgon_local.types import Detection, Intrinsics, Observation, Pose
from hsgon_local.types.errors import MissingDependencyError
from hsgon_local.types.interfaces import UsageReporting, WorkspaceLVLM, usage_of

CONFIG = LlamaCppConfig("/nonexistent/vlm.gguf", n_ctx=4096)
MMPROJ = "/nonexistent/mmproj.gguf"


class FakeVLM:
    """create_chat_completion only; answers from a function of the question text."""

    def __init__(self, answer) -> None:
        self.answer = answer
        self.calls: list[dict] = []

    def create_chat_completion(self, messages, **kwargs):
        self.calls.append({"messages": messages, **kwargs})
        text = next(part["text"] for part in messages[0]["content"] if part["type"] == "text")
        return {"choices": [{"message": {"role": "assistant", "content": self.answer(text)}}],
                "usage": {"prompt_tokens": 600, "completion_tokens": 4}}


@pytest.fixture
def vlm(monkeypatch):
    """Install a fake VLM behind the factories; returns a function making the adapter."""
    made: dict = {"handlers": [], "llamas": [], "schemas": []}

    def make_handler(family, mmproj_path):
        made["handlers"].append((family, mmproj_path))
        return ("handler", family)

    def create(path, **kwargs):
        assert kwargs["chat_handler"] == ("handler", made["handlers"][-1][0])
        assert kwargs["n_ctx"] == CONFIG.n_ctx and kwargs["n_threads"] == CONFIG.n_threads
        made["llamas"].append((path, kwargs))
        return made["fake"]

    monkeypatch.setattr(vlm_module, "make_chat_handler", make_handler)
    monkeypatch.setattr(vlm_module, "check_vlm_files", lambda model, mmproj, family: made["checked"].append(family))
    made["checked"] = []
    monkeypatch.setattr(runtime, "create_llama", create)
    monkeypatch.setattr(runtime, "make_grammar", lambda schema: made["schemas"].append(schema) or ("grammar", schema))
    monkeypatch.setattr(vlm_module, "make_gbnf_grammar", lambda text: made["gbnf"].append(text) or ("gbnf", text))
    made["gbnf"] = []

    def build(answer, **kwargs) -> LlamaCppWorkspaceLVLM:
        made["fake"] = FakeVLM(answer)
        kwargs.setdefault("mode", "per_object")  # the tests name batched mode where they mean it
        adapter = LlamaCppWorkspaceLVLM(CONFIG, MMPROJ, **kwargs)
        adapter.made, adapter.fake = made, made["fake"]
        return adapter

    return build


def frame() -> Observation:
    rgb = np.full((120, 160, 3), 90, dtype=np.uint8)
    return Observation(rgb, np.ones((120, 160), np.float32), Pose(0, 0, 0), Intrinsics(160, 120))


BREAD = Detection("bread", (10, 20, 50, 60))
CUP = Detection("cup", (90, 30, 140, 80))
BOOK = Detection("book", (60, 85, 100, 115))


def image_of(call: dict) -> np.ndarray:
    url = next(p["image_url"]["url"] for p in call["messages"][0]["content"] if p["type"] == "image_url")
    assert url.startswith("data:image/png;base64,")
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))).convert("RGB"))


def is_red(pixel) -> bool:
    return tuple(int(v) for v in pixel) == (255, 0, 0)


def question_of(call: dict) -> str:
    return next(p["text"] for p in call["messages"][0]["content"] if p["type"] == "text")


# ---------------------------------------------------------------- per object (the paper)


def test_per_object_asks_once_per_detection_with_only_its_box(vlm):
    adapter = vlm(lambda q: "On the Countertop." if "bread" in q else "the dining table", workspace_names=None)
    assert isinstance(adapter, WorkspaceLVLM) and isinstance(adapter, UsageReporting) and adapter.name == "llamacpp-vlm"
    answers = adapter.infer(frame(), [BREAD, CUP])
    assert answers == {0: "countertop", 1: "dining table"}
    calls = adapter.fake.calls
    assert [question_of(c) for c in calls] == [prompts.workspace_question("bread"), prompts.workspace_question("cup")]
    first, second = image_of(calls[0]), image_of(calls[1])
    assert first.shape == (120, 160, 3)
    assert is_red(first[20, 30]) and is_red(first[40, 10])  # the bread box's top and left edges
    assert not is_red(first[30, 115]) and not is_red(first[55, 90])  # no cup box in the bread's image
    assert is_red(second[30, 115]) and is_red(second[55, 90]) and not is_red(first[30, 40]) and not is_red(second[20, 30])
    assert tuple(first[40, 30]) == (90, 90, 90)  # inside the box: the frame itself
    for call in calls:
        assert call["temperature"] == 0.0 and call["grammar"] is None and call["repeat_penalty"] == 1.0
        assert call["messages"][0]["role"] == "user"
    assert adapter.made["handlers"] == [("llava", MMPROJ)]  # one Llama + handler for both queries
    assert usage_of(adapter) == {"requests": 2, "prompt_tokens": 1200, "completion_tokens": 8}
    assert usage_of(adapter) == {"requests": 0, "prompt_tokens": 0, "completion_tokens": 0}


def test_empty_answers_are_left_out(vlm):
    adapter = vlm(lambda q: "..." if "bread" in q else "shelf", workspace_names=None)
    assert adapter.infer(frame(), [BREAD, CUP]) == {1: "shelf"}
    adapter.infer(frame(), [BREAD, CUP])
    assert usage_of(adapter)["requests"] == 4  # no cache here: every detection is asked about every time


def test_no_detections_no_query(vlm):
    adapter = vlm(lambda q: "table")
    assert adapter.infer(frame(), []) == {}
    assert adapter.fake.calls == [] and adapter.made["llamas"] == []  # the model is not even loaded


# ---------------------------------------------------------------- batched


def test_batched_one_query_per_frame_numbered_boxes_and_grammar(vlm):
    adapter = vlm(lambda q: '{"1": "Countertop", "2": "the dining table", "3": "shelf"}', mode="batched",
                  workspace_names=None)
    assert adapter.infer(frame(), [BREAD, CUP, BOOK]) == {0: "countertop", 1: "dining table", 2: "shelf"}
    (call,) = adapter.fake.calls
    assert question_of(call) == prompts.batched_workspace_question(["bread", "cup", "book"])
    assert adapter.made["schemas"] == [prompts.batched_workspace_schema(3)]
    assert call["grammar"] == ("grammar", prompts.batched_workspace_schema(3))
    assert call["max_tokens"] >= 3 * 10
    image = image_of(call)
    for x1, y1, x2, y2 in (BREAD.box, CUP.box, BOOK.box):
        assert is_red(image[y1 + 6, x1]) and is_red(image[y2 - 1, x2 - 1])  # every box drawn
    assert is_red(image[max(0, 20 - 11) + 1, 10 + 2])  # the filled label tab above box 1
    assert usage_of(adapter)["requests"] == 1


def test_batched_unparsable_answer_names_nothing(vlm):
    adapter = vlm(lambda q: "I cannot see any boxes", mode="batched", workspace_names=None)
    assert adapter.infer(frame(), [BREAD, CUP]) == {}


def test_batched_partial_answer_keeps_what_it_names(vlm):
    adapter = vlm(lambda q: '{"2": "Desk", "7": "sofa"}', mode="batched", workspace_names=None)
    assert adapter.infer(frame(), [BREAD, CUP]) == {1: "desk"}


# ---------------------------------------------------------------- answers forced onto workspace names


def test_per_object_default_grammar_chooses_among_workspace_names(vlm):
    adapter = vlm(lambda q: '"dining table"' if "bread" in q else '"shelf"')
    assert adapter.infer(frame(), [BREAD, CUP]) == {0: "dining table", 1: "shelf"}
    choice = vlm_module.workspace_choice_gbnf(vlm_module.DEFAULT_WORKSPACE_NAMES)
    assert adapter.made["gbnf"] == [choice, choice] and adapter.made["schemas"] == []
    assert choice.startswith("root ::= name\n") and '"\\"dining table\\""' in choice
    for call, label in zip(adapter.fake.calls, ("bread", "cup"), strict=True):
        assert call["grammar"] == ("gbnf", choice)
        assert question_of(call).startswith(prompts.workspace_question(label))  # the paper's question, then the choices
        assert "Choose from: countertop, dining table," in question_of(call)
        assert call["max_tokens"] >= len("shelving unit") + 2  # room for the longest name a byte at a time
    assert adapter.made["checked"] == ["llava"]  # the files were checked once, at load


def test_per_object_answers_outside_the_names_or_cut_off_are_left_out(vlm):
    answers = {"bread": '"garden"', "cup": '"sh', "book": '"desk"'}
    adapter = vlm(lambda q: next(v for k, v in answers.items() if f"the {k}" in q), workspace_names=["Desk", "Shelf"])
    assert adapter.workspace_names == ("desk", "shelf")
    assert adapter.infer(frame(), [BREAD, CUP, BOOK]) == {2: "desk"}
    assert "Choose from: desk, shelf." in question_of(adapter.fake.calls[0])


def test_batched_grammar_offers_the_names_for_every_box(vlm):
    adapter = vlm(lambda q: '{"1": "desk", "2": "shelf", "3": "sofa"}', mode="batched", workspace_names=["desk", "shelf"])
    assert adapter.infer(frame(), [BREAD, CUP, BOOK]) == {0: "desk", 1: "shelf"}  # "sofa" was not offered
    (gbnf,) = adapter.made["gbnf"]
    assert gbnf == vlm_module.batched_choice_gbnf(3, ["desk", "shelf"])
    assert gbnf.splitlines() == ['root ::= "{" "\\"1\\": " name ", " "\\"2\\": " name ", " "\\"3\\": " name "}"',
                                 'name ::= "\\"desk\\"" | "\\"shelf\\""']
    assert adapter.fake.calls[0]["max_tokens"] >= 3 * (len('"1": "shelf", ') + 2)


def test_choice_grammars_compile_in_llama_cpp_and_escape_names():
    """The GBNF texts compile in llama.cpp; a name with quotes is written as its JSON string."""
    llama_cpp = pytest.importorskip("llama_cpp")
    names = ["desk", "tv stand", 'odd "quoted" name']
    for text in (vlm_module.workspace_choice_gbnf(names), vlm_module.batched_choice_gbnf(2, names)):
        assert llama_cpp.LlamaGrammar.from_string(text, verbose=False)._grammar  # parses
    assert json.loads('"odd \\"quoted\\" name"') in names  # the escaped literal is the JSON of the name


@pytest.mark.parametrize("names", [[], ["desk", ""], ["Desk", "desk"], ["...", "shelf"]])
def test_bad_workspace_names_are_refused(names):
    with pytest.raises(ValueError, match="workspace_names"):
        LlamaCppWorkspaceLVLM(CONFIG, MMPROJ, workspace_names=names)


# ---------------------------------------------------------------- families, wiring, the real grammar


@pytest.mark.parametrize("family", ["qwen2vl", "llava16", "mtmd", "smolvlm"])
def test_family_picks_its_chat_handler(vlm, family):
    adapter = vlm(lambda q: "desk", family=family)
    adapter.infer(frame(), [BREAD])
    assert adapter.made["handlers"] == [(family, MMPROJ)]


def test_bad_arguments():
    with pytest.raises(ValueError, match="mode"):
        LlamaCppWorkspaceLVLM(CONFIG, MMPROJ, mode="sometimes")
    with pytest.raises(ValueError, match="family"):
        LlamaCppWorkspaceLVLM(CONFIG, MMPROJ, family="gpt")


def test_every_family_names_a_handler_this_llama_cpp_has():
    pytest.importorskip("llama_cpp")
    from llama_cpp import llama_chat_format

    for family, class_name in vlm_module.VLM_FAMILIES.items():
        assert hasattr(llama_chat_format, class_name), family
    with pytest.raises(vlm_module.VLMFileProblem, match="--mmproj"):
        vlm_module.make_chat_handler("llava", MMPROJ)


def test_batched_grammar_for_real_on_a_text_model():
    """The batched schema's grammar, run by real llama.cpp (SmolLM2, text only), always parses."""
    try:
        runtime.import_llama_cpp()
        path = load_registry().get("smollm2-135m-instruct-q4_1").resolve()
    except (MissingDependencyError, ModelNotFoundError) as exc:
        skip_or_fail(str(exc))
    grammar = runtime.make_grammar(prompts.batched_workspace_schema(3))
    assert '"\\"1\\""' in grammar._grammar and '"\\"3\\""' in grammar._grammar
    handle = LlamaRuntime(runtime.load_llama(LlamaCppConfig(str(path))))
    question = prompts.batched_workspace_question(["bread", "cup", "book"])
    with handle.lock:
        handle.forget_prefix()
        tokens, _ = handle.render(handle.prompt_mode(None), "You answer only with JSON.", question)
        out = handle.llama.create_completion(tokens, grammar=grammar, temperature=0.0, max_tokens=60)
    text = out["choices"][0]["text"]
    answers = prompts.parse_batched_answer(text, 3)
    assert set(answers) <= {0, 1, 2} and answers, text


# ---------------------------------------------------------------- compact prompt, overview-only layout (issue 22)


def test_compact_prompt_is_short_and_the_grammar_still_holds_the_names(vlm):
    adapter = vlm(lambda q: '"shelf"', prompt="compact", workspace_names=["desk", "shelf"])
    assert adapter.infer(frame(), [BREAD]) == {0: "shelf"}
    call = adapter.fake.calls[0]
    assert question_of(call) == "Workspace of the bread in the red box?"
    assert "Choose from" not in question_of(call) and call["grammar"] == ("gbnf", adapter.made["gbnf"][0])
    assert adapter.made["gbnf"] == [vlm_module.workspace_choice_gbnf(["desk", "shelf"])]
    batched = vlm(lambda q: '{"1": "desk", "2": "sofa"}', mode="batched", prompt="compact",
                  workspace_names=["desk", "shelf"])
    assert batched.infer(frame(), [BREAD, CUP]) == {0: "desk"}  # "sofa" is not an allowed name
    text = question_of(batched.fake.calls[0])
    assert text == "Workspace of each object in the numbered red boxes (1: bread, 2: cup)?"
    assert batched.made["gbnf"][-1] == vlm_module.batched_choice_gbnf(2, ["desk", "shelf"])


@pytest.mark.parametrize(("kwargs", "needle"), [({"prompt": "tiny"}, "prompt"), ({"views": "tiles"}, "views"),
                                                 ({"prompt": "compact", "workspace_names": None}, "workspace_names")])
def test_bad_prompt_or_views_are_refused(kwargs, needle):
    with pytest.raises(ValueError, match=needle):
        LlamaCppWorkspaceLVLM(CONFIG, MMPROJ, **kwargs)


FAKE, ROW, BREAK2, GLOBAL, NL = 4, 7, 392, 5, 9  # token ids as mtmd writes them (any ids: only their places count)


def test_overview_layout_leaves_the_tiles_and_their_delimiters_out():
    """mtmd's idefics3 layout of a 1x2 grid: text + <fake><row_1_col_1>, tile, <fake><row_1_col_2>, tile,
    "\\n\\n"<fake><global-img>, overview, <fake> + the question. Kept: SmolVLM's unsplit layout."""
    tile1, tile2, overview = object(), object(), object()
    chunks = [("text", [1, 95, FAKE, ROW]), ("media", tile1), ("text", [FAKE, ROW + 1]), ("media", tile2),
              ("text", [BREAK2, FAKE, GLOBAL]), ("media", overview), ("text", [FAKE, 358, 3])]
    laid = vlm_module.overview_layout(chunks)
    assert len(laid) == 3 and laid[1] is overview
    assert list(laid[0].tokens) == [1, 95, FAKE, GLOBAL] and list(laid[2].tokens) == [FAKE, 358, 3]


def test_overview_layout_keeps_a_prompt_without_tiles_and_refuses_a_strange_one():
    image = object()
    laid = vlm_module.overview_layout([("text", [1, 2]), ("media", image), ("text", [3])])
    assert [list(c.tokens) if isinstance(c, vlm_module._TextChunk) else c for c in laid] == [[1, 2], image, [3]]
    with pytest.raises(vlm_module.VLMFileProblem, match="--vlm-views overview"):  # two images, no delimiters
        vlm_module.overview_layout([("media", object()), ("media", object()), ("text", [3])])


def test_overview_only_is_refused_for_a_projector_without_an_overview(tmp_path, monkeypatch):
    monkeypatch.setattr(vlm_module, "gguf_metadata", lambda path: {"clip.projector_type": "qwen2vl_merger"})
    with pytest.raises(vlm_module.VLMFileProblem, match="--vlm-views overview: .* qwen2vl_merger projector"):
        vlm_module.check_overview_projector(str(tmp_path / "mmproj.gguf"))
    monkeypatch.setattr(vlm_module, "gguf_metadata", lambda path: {"clip.projector_type": "idefics3"})
    vlm_module.check_overview_projector(str(tmp_path / "mmproj.gguf"))  # SmolVLM's: accepted


def test_the_new_config_fields_leave_the_config_as_it_was_at_their_defaults():
    from hsgon_local.adapters.llamacpp.config import LlamaCppVLMConfig

    data = LlamaCppVLMConfig(model="m.gguf", mmproj="p.gguf").to_dict()
    assert "views" not in data and "prompt" not in data  # the digest of every earlier configuration is unchanged
    changed = LlamaCppVLMConfig(model="m.gguf", mmproj="p.gguf", views="overview", prompt="compact").to_dict()
    assert changed["views"] == "overview" and changed["prompt"] == "compact"


@pytest.mark.parametrize(("field", "flag"), [("views", "--vlm-views"), ("prompt", "--vlm-prompt")])
def test_a_bad_view_or_prompt_is_refused_before_any_file_is_read(field, flag):
    from hsgon_local.adapters.llamacpp.config import LlamaCppVLMConfig

    from hsgon_local.config.adapter_registry import BuildContext, ConfigError

    config = LlamaCppVLMConfig(model="/nonexistent/m.gguf", mmproj="/nonexistent/p.gguf", **{field: "tiles"})
    with pytest.raises(ConfigError, match=f"{flag} must be one of"):
        config.build(BuildContext(seed=0))


@pytest.mark.parametrize("flag", ["--vlm-views", "--vlm-prompt"])
def test_the_command_line_refuses_a_bad_view_or_prompt_in_one_line(flag, capsys):
    from hsgon_local.cli import main

    with pytest.raises(SystemExit) as info:
        main(["config", "show", "--perception", "models", "--lvlm", "llamacpp-vlm", flag, "tiles"])
    err = capsys.readouterr().err
    assert info.value.code == 2 and flag in err and "Traceback" not in err
