"""The OpenCLIP encoders on a small CLIP with random weights built here, saved as OpenCLIP's hub folder
(``open_clip_config.json`` + ``open_clip_pytorch_model.bin``) and as a bare checkpoint, and loaded back.

Random weights say nothing about quality: shapes, normalisation, determinism, the embedding's use in
association, the run config, and the refusals (a folder without weights, a checkpoint without an architecture,
missing weights naming the registry entry, missing packages naming the extra).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import skip_or_fail

from hsgon_local.graph.association import OBJECT_MATCH_COSINE
from hsgon_local.graph.local_graph import LocalObject, LocalSceneGraph
from hsgon_local.graph.points import PointCloud
from hsgon_local.graph.scene_graph import HierarchicalSceneGraph
from hsgon_local.types import Intrinsics, Observation, Pose
from hsgon_local.types.errors import MissingDependencyError, UserError
from hsgon_local.types.interfaces import ImageEncoder, TextEncoder

TINY_CLIP = {
    "embed_dim": 16,
    "vision_cfg": {"image_size": 32, "layers": 1, "width": 32, "head_width": 16, "patch_size": 16},
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1},
}
PREPROCESS = {"mean": [0.48145466, 0.4578275, 0.40821073], "std": [0.26862954, 0.26130258, 0.27577711],
              "interpolation": "bicubic", "resize_mode": "shortest"}


@pytest.fixture(scope="module")
def clip_modules():
    try:
        import open_clip
        import torch
    except ImportError:
        skip_or_fail("torch and open_clip_torch are not installed (extra openclip)")
    torch.set_num_threads(1)
    return torch, open_clip


@pytest.fixture(scope="module")
def folder(clip_modules, tmp_path_factory) -> Path:
    torch, open_clip = clip_modules
    torch.manual_seed(0)
    model = open_clip.CLIP(**TINY_CLIP)
    path = tmp_path_factory.mktemp("tiny-openclip") / "clip"
    path.mkdir()
    (path / "open_clip_config.json").write_text(json.dumps({"model_cfg": TINY_CLIP, "preprocess_cfg": PREPROCESS}))
    torch.save(model.state_dict(), path / "open_clip_pytorch_model.bin")
    return path


def frame(width: int = 90, height: int = 60, seed: int = 0) -> Observation:
    rgb = np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)
    return Observation(rgb, np.full((height, width), 1.5, np.float32), Pose(0.0, 0.0, 0.0), Intrinsics(width, height))


def test_text_rows_are_unit_deterministic_and_batch_independent(folder):
    from hsgon_local.adapters.openclip.encoders import OpenClipTextEncoder

    encoder = OpenClipTextEncoder(folder)
    assert isinstance(encoder, TextEncoder) and encoder.dim == 16
    rows = encoder.encode(["mug", "a kitchen counter top", "mug"])
    assert rows.shape == (3, 16) and rows.dtype == np.float32
    assert np.allclose(np.linalg.norm(rows, axis=1), 1.0, atol=1e-5)
    assert np.array_equal(rows[0], rows[2]) and not np.allclose(rows[0], rows[1])
    assert np.allclose(OpenClipTextEncoder(folder).encode(["a kitchen counter top"])[0], rows[1], atol=1e-5)
    assert encoder.encode([]).shape == (0, 16)


def test_image_rows_per_box(folder):
    from hsgon_local.adapters.openclip.encoders import OpenClipImageEncoder
    from hsgon_local.adapters.transformers.models import BoxError

    encoder = OpenClipImageEncoder(folder)
    assert isinstance(encoder, ImageEncoder)
    observation = frame(seed=1)
    rows = encoder.encode_images(observation, [(0, 0, 45, 60), (45, 0, 90, 60), (0, 0, 45, 60)])
    assert rows.shape == (3, 16) and np.allclose(np.linalg.norm(rows, axis=1), 1.0, atol=1e-5)
    assert np.array_equal(rows[0], rows[2]) and not np.allclose(rows[0], rows[1])
    assert encoder.encode_images(observation, []).shape == (0, 16)
    with pytest.raises(BoxError, match="no pixels inside"):
        encoder.encode_images(observation, [(-50, -50, -10, -10)])


def test_a_bare_checkpoint_loads_with_its_architecture(folder, clip_modules, tmp_path):
    from hsgon_local.adapters.openclip.encoders import OpenClipModelError, OpenClipTextEncoder

    _, open_clip = clip_modules
    config_dir = tmp_path / "configs"
    config_dir.mkdir()
    (config_dir / "tiny-clip-test.json").write_text(json.dumps(TINY_CLIP))
    open_clip.add_model_config(config_dir)  # a user's own architecture name, as OpenCLIP registers them
    from_file = OpenClipTextEncoder(folder / "open_clip_pytorch_model.bin", architecture="tiny-clip-test")
    assert np.allclose(from_file.encode(["mug"]), OpenClipTextEncoder(folder).encode(["mug"]), atol=1e-6)
    with pytest.raises(OpenClipModelError, match="--clip-architecture"):
        OpenClipTextEncoder(folder / "open_clip_pytorch_model.bin")
    with pytest.raises(OpenClipModelError, match="unknown OpenCLIP architecture"):
        OpenClipTextEncoder(folder / "open_clip_pytorch_model.bin", architecture="ViT-Nope")
    with pytest.raises(OpenClipModelError, match="could not be loaded") as info:  # weights of another shape
        OpenClipTextEncoder(folder / "open_clip_pytorch_model.bin", architecture="RN50")
    assert "\n" not in str(info.value)


def test_folders_without_config_or_weights_are_refused(folder, tmp_path):
    from hsgon_local.adapters.openclip.encoders import OpenClipModelError, OpenClipTextEncoder

    (tmp_path / "open_clip_config.json").write_text((folder / "open_clip_config.json").read_text())
    with pytest.raises(OpenClipModelError, match="holds no weights"):  # open_clip itself goes on with random weights
        OpenClipTextEncoder(tmp_path)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(OpenClipModelError, match="no open_clip_config.json"):
        OpenClipTextEncoder(empty)
    with pytest.raises(OpenClipModelError, match="does not exist"):
        OpenClipTextEncoder(tmp_path / "gone.bin", architecture="ViT-B-32")


def mug_view(embedding: np.ndarray, dx: float) -> LocalSceneGraph:
    points = np.array([[dx + x, 0.9 + y, 1.0] for x in (0.0, 0.02, 0.04) for y in (0.0, 0.02, 0.04)])
    return LocalSceneGraph([LocalObject("mug", (0, 0, 10, 10), PointCloud.of(points), None, embedding)], [], {})


def test_image_embeddings_decide_association(folder):
    from hsgon_local.adapters.openclip.encoders import OpenClipImageEncoder

    encoder = OpenClipImageEncoder(folder)
    observation = frame(seed=2)
    observation.rgb[:, 45:] = 255 - observation.rgb[:, 45:] // 8  # the right half looks nothing like the left
    a, a_again, b = encoder.encode_images(observation, [(5, 5, 40, 55), (6, 5, 41, 55), (50, 5, 85, 55)])
    assert float(a @ a_again) >= OBJECT_MATCH_COSINE
    for second, nodes in [(a_again, 1), (b, 1 if float(a @ b) >= OBJECT_MATCH_COSINE else 2)]:
        graph = HierarchicalSceneGraph()
        graph.merge(mug_view(a, 0.0))
        graph.merge(mug_view(second, 0.01))  # the same points, shifted by 1 cm
        assert len(graph.objects) == nodes
    far = (a - (a @ b) * b) / np.linalg.norm(a - (a @ b) * b)  # orthogonal to b: cosine 0
    graph = HierarchicalSceneGraph()
    graph.merge(mug_view(b, 0.0))
    graph.merge(mug_view(far.astype(np.float32), 0.01))
    assert len(graph.objects) == 2


def test_run_config_builds_from_a_registry_name_and_names_it_when_absent(folder, monkeypatch, tmp_path):
    import shutil

    from hsgon_local.adapters.openclip.config import OpenClipImageConfig, OpenClipTextConfig

    from hsgon_local.config.adapter_registry import BuildContext
    from hsgon_local.config.run_config import adapter_class
    from hsgon_local.models.registry import REPO_REGISTRY

    registry = json.loads(REPO_REGISTRY.read_text())
    if not any(m["name"] == "openclip-vit-b-32" for m in registry["models"]):  # the entry this adapter proposes
        registry["models"].append({
            "name": "openclip-vit-b-32", "role": "text_encoder", "format": "openclip", "file": "openclip-vit-b-32",
            "is_dir": True, "sha256": None, "size_bytes": None, "license": "MIT",
            "sources": [{"kind": "hub", "repo": "laion/CLIP-ViT-B-32-laion2B-s34B-b79K",
                         "url": "https://huggingface.co/laion/CLIP-ViT-B-32-laion2B-s34B-b79K"}]})
        (tmp_path / "registry.json").write_text(json.dumps(registry))
        monkeypatch.setenv("HSGON_MODEL_REGISTRY", str(tmp_path / "registry.json"))
    models = tmp_path / "models"
    monkeypatch.setenv("HSGON_MODELS_DIR", str(models))
    monkeypatch.setenv("HSGON_SHARED", str(tmp_path / "no-shared"))
    assert adapter_class("openclip-text", "text_encoder") is OpenClipTextConfig
    with pytest.raises(UserError) as info:
        OpenClipTextConfig().build(BuildContext())
    message = str(info.value)
    assert "\n" not in message and "openclip-vit-b-32" in message and "huggingface.co/laion" in message
    shutil.copytree(folder, models / "openclip-vit-b-32" / "openclip-vit-b-32")
    assert OpenClipTextConfig().build(BuildContext()).encode(["mug"]).shape == (1, 16)
    assert OpenClipImageConfig().build(BuildContext()).encode_images(frame(), [(0, 0, 9, 9)]).shape == (1, 16)
    assert OpenClipTextConfig(model=str(folder)).build(BuildContext()).dim == 16


def test_missing_packages_name_the_extra(monkeypatch, folder):
    from hsgon_local.adapters.openclip.encoders import OpenClipImageEncoder

    monkeypatch.setitem(sys.modules, "open_clip", None)
    with pytest.raises(MissingDependencyError) as info:
        OpenClipImageEncoder(folder)
    assert "\n" not in str(info.value) and "open_clip_torch is not installed" in str(info.value)
    assert "hsgon-local[openclip]" in str(info.value)
