"""Requantised copies: a round trip on the real SmolLM2 (the copy loads, its sha256 is registered, a
decision on it is grammar-valid), and the user registry's refusals."""

from __future__ import annotations

import json
import re

import pytest
from conftest import skip_or_fail
from fakes import workspace_graph

from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.models.registry import (
    USER_REGISTRY_FILE,
    ModelNotFoundError,
    RegistryError,
    load_registry,
    sha256_file,
    user_models_dir,
)
from hsgon_local.models.tools.quantize import QuantizeError, copy_name, quantize
from hsgon_local.types.errors import MissingDependencyError, UserError

SMOLLM2 = "smollm2-135m-instruct-q4_1"


@pytest.fixture
def user_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("HSGON_MODELS_DIR", str(tmp_path))
    return tmp_path


def kitchen() -> HierarchicalSceneGraph:
    return workspace_graph([("countertop", ["bread", "toaster"]), ("bed", ["pillow"]), ("sink", [])])

def test_quantize_round_trip_on_smollm2(user_dir):
    try:
        from hsgon_local.adapters.llamacpp.ranker import LlamaCppRanker
        from hsgon_local.adapters.llamacpp.runtime import LlamaCppConfig

        load_registry().get(SMOLLM2).resolve()
        copy = quantize(SMOLLM2, "q4_0", folder=user_dir)
    except (MissingDependencyError, ModelNotFoundError) as exc:
        skip_or_fail(str(exc))
    assert copy.source_type == "Q4_1" and copy.path.parent.parent == user_dir
    registry = load_registry()  # the packaged manifest plus the user registry in $HSGON_MODELS_DIR
    entry = registry.get(copy_name(SMOLLM2, "q4_0"))
    assert entry.sha256 == sha256_file(copy.path) and entry.size_bytes == copy.path.stat().st_size
    assert "requantised from Q4_1" in entry.description and entry.sources[0].derived_from == SMOLLM2
    assert entry.resolve(verify=True) == copy.path
    assert copy.path.read_bytes()[:4] == b"GGUF" and sha256_file(copy.path) != registry.get(SMOLLM2).sha256
    graph = kitchen()
    ranker = LlamaCppRanker(LlamaCppConfig(str(entry.resolve()), max_tokens=48, timeout_s=300.0))
    ranking = ranker.rank("bread", graph, {"ws_1"})
    assert ranking.candidates and {c.node_id for c in ranking.candidates} <= {"ws_0", "ws_2"}
    raw = ranking.info["raw"]  # grammar-valid: the JSON opening, then only allowed keys (maybe cut at a repeat)
    assert re.match(r'\{\s*"ranking"\s*:\s*\[\s*"', raw), raw
    assert set(re.findall(r'"([^"]+\(ws_\d+\))"', raw)) <= {"countertop(ws_0)", "sink(ws_2)"}
    with pytest.raises(QuantizeError, match="already recorded"):
        quantize(SMOLLM2, "q4_0", folder=user_dir)


def test_bad_type_and_non_llm_are_refused(user_dir):
    with pytest.raises(QuantizeError, match="q4_0, q8_0"):
        quantize(SMOLLM2, "q3_k")
    with pytest.raises(QuantizeError, match="only GGUF language models"):
        quantize("minilm-l6-v2-int8", "q4_0")
    with pytest.raises(UserError):
        quantize("no-such-model", "q4_0")  # UnknownModelError is a LookupError, the CLI's "bad input"


def test_user_registry_default_folder_and_refusals(user_dir):
    assert user_models_dir() == user_dir
    assert load_registry().names() == load_registry(user=False).names()  # no user registry yet: nothing added
    (user_dir / USER_REGISTRY_FILE).write_text("{broken")
    with pytest.raises(RegistryError, match="not valid JSON"):
        load_registry()
    (user_dir / USER_REGISTRY_FILE).write_text(json.dumps({"schema": "hsgon-user-models/1", "models": [
        {**load_registry(user=False).get(SMOLLM2).to_dict()}]}))
    with pytest.raises(RegistryError, match="already listed"):
        load_registry()
    (user_dir / USER_REGISTRY_FILE).write_text(json.dumps({"models": []}))
    with pytest.raises(RegistryError, match="not a user model registry"):
        load_registry()


def test_cli_quantize_and_its_bad_input(user_dir, capsys):
    from hsgon_local.cli import main

    assert main(["models", "quantize", "minilm-l6-v2-int8", "--type", "q4_0"]) == 2
    assert "only GGUF language models" in capsys.readouterr().err
    assert main(["models", "quantize", "no-such-model", "--type", "q4_0"]) == 2
    with pytest.raises(SystemExit):
        main(["models", "quantize", SMOLLM2, "--type", "q2_k"])  # argparse refuses the choice
    try:
        load_registry().get(SMOLLM2).resolve()
        import llama_cpp  # noqa: F401
    except (ImportError, ModelNotFoundError) as exc:
        skip_or_fail(str(exc))
    capsys.readouterr()
    assert main(["models", "quantize", SMOLLM2, "--type", "q8_0", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["name"] == copy_name(SMOLLM2, "q8_0") and out["source_type"] == "Q4_1"
    assert main(["models", "path", copy_name(SMOLLM2, "q8_0"), "--verify"]) == 0
    assert capsys.readouterr().out.strip() == out["path"]
