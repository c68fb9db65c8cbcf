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


# ---------------------------------------------------------------- the int8 CenterNet (onnxruntime static quantisation)


def real_frame(shared_dir, size: int = 224):
    import numpy as np
    from PIL import Image

    from hsgon_local.types import Intrinsics, Observation, Pose

    rgb = Image.open(shared_dir / "ithor" / "frames" / "FloorPlan1_first_person.png").convert("RGB").resize((size, size))
    return Observation(np.asarray(rgb), np.zeros((size, size), np.float32), Pose(0, 0, 0), Intrinsics(size, size, 90.0))


def test_int8_centernet_round_trip_and_a_replaced_file_is_refused(user_dir, shared_dir):
    pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    from hsgon_local.adapters.onnx.config import CenterNetConfig

    from hsgon_local.config.adapter_registry import BuildContext
    from hsgon_local.envs.calibration import calibration_frames
    from hsgon_local.models.files import ModelFileProblem
    from hsgon_local.models.tools.quantize_onnx import head_nodes, quantize_detector

    try:
        load_registry().get("centernet-coco80").resolve(verify=True)
    except ModelNotFoundError as exc:
        skip_or_fail(str(exc))
    frames = calibration_frames()
    assert len(frames) >= 20 and all(f.shape == (224, 224, 3) for f in frames)
    copy = quantize_detector("centernet-coco80", frames=frames[:4])  # a few views: the round trip, not the quality
    assert copy.entry.name == "centernet-coco80-int8" and copy.entry.sha256 == sha256_file(copy.path)
    assert load_registry().get("centernet-coco80-int8").resolve() == copy.path
    import onnx

    model = onnx.load(str(copy.path))
    ops = {n.op_type for n in model.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear"} <= ops and "TopK" in ops  # quantised body, float decoding
    assert all(not n.name.startswith("tower_0/MobilenetV3") for n in model.graph.node if n.name in head_nodes(model))
    detector = CenterNetConfig(model="centernet-coco80-int8").build(BuildContext())
    detections = detector.detect(real_frame(shared_dir))
    assert all(d.label and 0.0 < d.score <= 1.0 for d in detections)
    with pytest.raises(UserError, match="already recorded"):
        quantize_detector("centernet-coco80", frames=frames[:1])
    with pytest.raises(UserError, match="only centernet-coco80"):
        quantize_detector("nanodet-coco80", frames=frames[:1])
    copy.path.write_bytes(copy.path.read_bytes()[:-16] + b"\0" * 16)  # same size, other bytes
    with pytest.raises(ModelFileProblem, match="--detector-model.*not the registry's centernet-coco80-int8"):
        CenterNetConfig(model="centernet-coco80-int8").build(BuildContext())
