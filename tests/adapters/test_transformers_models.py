"""The transformers adapters (LangSAM segmenter, BLIP encoders) on small models with random weights built here.

GroundingDINO, SAM, SAM2 and BLIP are built from tiny configs, saved with ``save_pretrained`` into a temporary
folder and loaded back through the adapters and their run configs, as a user's downloaded folders would be.
Random weights say nothing about quality: these tests check shapes, frame coordinates, normalisation, the
box -> mask chain, determinism, the image embedding's use in association and the refusals.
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
from hsgon_local.types.interfaces import ImageEncoder, Segmenter, TextEncoder

MINILM_TOKENIZER = "minilm-l6-v2-tokenizer"  # a real BERT uncased tokenizer.json from PyPI: GroundingDINO's and BLIP's


@pytest.fixture(scope="module")
def tf():
    try:
        import torch
        import transformers
    except ImportError:
        skip_or_fail("torch and transformers are not installed (extra transformers)")
    torch.set_num_threads(1)
    return torch, transformers


@pytest.fixture(scope="module")
def bert_tokenizer(tf):
    from hsgon_local.models.registry import ModelError, load_registry

    try:
        path = load_registry().get(MINILM_TOKENIZER).resolve()
    except ModelError as exc:
        skip_or_fail(f"the BERT tokenizer {MINILM_TOKENIZER} is missing ({exc})")
    return tf[1].BertTokenizerFast(tokenizer_file=str(path))


def tiny_grounding_dino(tf, tokenizer, folder: Path) -> Path:
    torch, t = tf
    torch.manual_seed(0)
    config = t.GroundingDinoConfig(
        backbone_config=t.SwinConfig(embed_dim=16, depths=[1, 1, 1, 1], num_heads=[1, 1, 1, 1], window_size=4,
                                     out_features=["stage2", "stage3", "stage4"]),
        text_config=t.BertConfig(vocab_size=tokenizer.vocab_size, hidden_size=32, num_hidden_layers=1,
                                 num_attention_heads=2, intermediate_size=32, max_position_embeddings=64),
        d_model=32, encoder_layers=1, decoder_layers=2, encoder_ffn_dim=32, decoder_ffn_dim=32, num_queries=30,
        encoder_attention_heads=2, decoder_attention_heads=2, max_text_len=64)
    t.GroundingDinoForObjectDetection(config).save_pretrained(folder)
    images = t.GroundingDinoImageProcessor(size={"shortest_edge": 64, "longest_edge": 96})
    t.GroundingDinoProcessor(image_processor=images, tokenizer=tokenizer).save_pretrained(folder)
    return folder


def tiny_sam(tf, folder: Path) -> Path:
    torch, t = tf
    torch.manual_seed(0)
    vision = t.SamVisionConfig(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, mlp_dim=64, image_size=64,
                               patch_size=16, output_channels=32, global_attn_indexes=[1], window_size=2, num_pos_feats=16)
    config = t.SamConfig(vision_config=vision,
                         prompt_encoder_config=t.SamPromptEncoderConfig(hidden_size=32, image_size=64, patch_size=16,
                                                                        mask_input_channels=4),
                         mask_decoder_config=t.SamMaskDecoderConfig(hidden_size=32, num_hidden_layers=2,
                                                                    num_attention_heads=2, mlp_dim=64,
                                                                    iou_head_hidden_dim=32))
    t.SamModel(config).save_pretrained(folder)
    images = t.SamImageProcessor(size={"longest_edge": 64}, pad_size={"height": 64, "width": 64},
                                 mask_size={"longest_edge": 16})
    t.SamProcessor(image_processor=images).save_pretrained(folder)
    return folder


def tiny_sam2(tf, folder: Path) -> Path:
    torch, t = tf
    torch.manual_seed(0)
    # feature sizes = image size / 4, 8, 16; no stage may start with the global-attention block
    backbone = t.Sam2HieraDetConfig(hidden_size=16, num_attention_heads=1, blocks_per_stage=[1, 1, 2, 1],
                                    embed_dim_per_stage=[16, 32, 64, 128], num_attention_heads_per_stage=[1, 1, 1, 1],
                                    window_size_per_stage=[2, 2, 2, 2], global_attention_blocks=[3], image_size=[64, 64],
                                    window_positional_embedding_background_size=[2, 2])
    vision = t.Sam2VisionConfig(backbone_config=backbone, backbone_channel_list=[128, 64, 32, 16],
                                backbone_feature_sizes=[[16, 16], [8, 8], [4, 4]], fpn_hidden_size=32)
    config = t.Sam2Config(vision_config=vision,
                          prompt_encoder_config=t.Sam2PromptEncoderConfig(hidden_size=32, image_size=64, patch_size=16,
                                                                          mask_input_channels=4),
                          mask_decoder_config=t.Sam2MaskDecoderConfig(hidden_size=32, mlp_dim=64, num_attention_heads=2,
                                                                      iou_head_hidden_dim=32))
    t.Sam2Model(config).save_pretrained(folder)
    images = t.Sam2ImageProcessor(size={"height": 64, "width": 64}, mask_size={"height": 16, "width": 16})
    t.Sam2Processor(image_processor=images).save_pretrained(folder)
    return folder


def tiny_blip(tf, tokenizer, folder: Path, retrieval: bool = True) -> Path:
    torch, t = tf
    torch.manual_seed(0)
    # BLIP's vocabulary is BERT's plus [DEC] and [ENC] (its bos id is the first of them)
    text = t.BlipTextConfig(vocab_size=tokenizer.vocab_size + 2, hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                            intermediate_size=32, encoder_hidden_size=32, max_position_embeddings=64)
    vision = t.BlipVisionConfig(hidden_size=32, intermediate_size=32, num_hidden_layers=1, num_attention_heads=2,
                                image_size=32, patch_size=16, initializer_range=0.02)  # its default 1e-10: all zero
    config = t.BlipConfig(text_config=text.to_dict(), vision_config=vision.to_dict(), image_text_hidden_size=16,
                          projection_dim=16)
    model = t.BlipForImageTextRetrieval(config) if retrieval else t.BlipModel(config)
    model.save_pretrained(folder)
    images = t.BlipImageProcessor(size={"height": 32, "width": 32})
    t.BlipProcessor(image_processor=images, tokenizer=tokenizer).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def models(tf, bert_tokenizer, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("tiny-transformers")
    return {
        "grounding": tiny_grounding_dino(tf, bert_tokenizer, root / "grounding"),
        "sam": tiny_sam(tf, root / "sam"),
        "sam2": tiny_sam2(tf, root / "sam2"),
        "blip": tiny_blip(tf, bert_tokenizer, root / "blip"),
        "blip-model": tiny_blip(tf, bert_tokenizer, root / "blip-model", retrieval=False),
    }


def frame(width: int = 90, height: int = 60, seed: int = 0) -> Observation:
    rgb = np.random.default_rng(seed).integers(0, 256, (height, width, 3), dtype=np.uint8)
    depth = np.full((height, width), 1.5, dtype=np.float32)
    return Observation(rgb, depth, Pose(0.0, 0.0, 0.0), Intrinsics(width, height, 90.0))


def segmenter(models, sam: str = "sam2", **options):
    from hsgon_local.adapters.transformers.models import LangSamSegmenter

    return LangSamSegmenter(models["grounding"], models[sam], **options)


# ---------------------------------------------------------------- LangSAM


@pytest.mark.parametrize("sam", ["sam", "sam2"])
def test_boxes_feed_sam_and_masks_come_back_per_box_in_frame_pixels(models, sam):
    langsam = segmenter(models, sam, box_threshold=0.0, max_instances=5)
    assert isinstance(langsam, Segmenter) and langsam.sam_kind == sam
    observation = frame(90, 60)  # not square: frame coordinates must survive the model's resize and padding
    boxes = langsam.ground(observation, ["Mug", "dining table"])
    assert 1 <= len(boxes) <= 5
    assert [score for _, score, _ in boxes] == sorted((score for _, score, _ in boxes), reverse=True)
    for name, score, (x1, y1, x2, y2) in boxes:
        assert name in ("mug", "dining table") and 0.0 <= score <= 1.0
        assert 0 <= x1 < x2 <= 90 and 0 <= y1 < y2 <= 60
    segments = langsam.segment(observation, ["Mug", "dining table"])
    assert [(s.name, s.box) for s in segments] == [(name, box) for name, _, box in boxes]
    for segment in segments:
        x1, y1, x2, y2 = segment.box
        assert segment.mask.shape == (60, 90) and segment.mask.dtype == bool
        assert segment.mask.any() and not segment.mask[:y1].any() and not segment.mask[y2:].any()
        assert not segment.mask[:, :x1].any() and not segment.mask[:, x2:].any()  # kept inside its box
    usage = langsam.pop_usage()
    assert usage["boxes"] == 2 * len(boxes) and langsam.pop_usage()["boxes"] == 0


def test_a_sam_folder_without_processor_files_gets_the_default_processor(models, tmp_path):
    import shutil

    from PIL import Image

    for kind in ("sam", "sam2"):
        bare = tmp_path / f"{kind}-bare"
        shutil.copytree(models[kind], bare)
        for name in ("processor_config.json", "preprocessor_config.json"):
            (bare / name).unlink(missing_ok=True)
        langsam = segmenter({"grounding": models["grounding"], "bare": bare}, "bare")
        masks = langsam.masks_for_boxes(Image.fromarray(frame(90, 60).rgb), [(5, 5, 30, 40)])
        assert len(masks) == 1 and masks[0].shape == (60, 90) and masks[0][5:40, 5:30].any()


def test_masks_for_given_boxes_match_the_boxes(models):
    from PIL import Image

    langsam = segmenter(models, "sam")
    image = Image.fromarray(frame(90, 60).rgb)
    boxes = [(5, 5, 30, 40), (40, 10, 88, 58), (0, 0, 90, 60)]
    masks = langsam.masks_for_boxes(image, boxes)
    assert len(masks) == 3
    for mask, (x1, y1, x2, y2) in zip(masks, boxes, strict=True):
        outside = mask.copy()
        outside[y1:y2, x1:x2] = False
        assert mask.shape == (60, 90) and mask[y1:y2, x1:x2].any() and not outside.any()
    assert langsam.masks_for_boxes(image, []) == []


def test_thresholds_nms_and_the_instance_cap(models):
    observation = frame()
    everything = segmenter(models, box_threshold=0.0, nms_iou=1.0, max_instances=1000).ground(observation, ["cup"])
    assert len(everything) == 30  # one box per query that lands in the frame: no NMS at IoU 1
    assert len(segmenter(models, box_threshold=0.0, max_instances=3).ground(observation, ["cup"])) == 3
    top = max(score for _, score, _ in everything)
    assert segmenter(models, box_threshold=min(1.0, top + 1e-6)).ground(observation, ["cup"]) == []


def test_same_name_overlaps_are_suppressed_best_first():
    from hsgon_local.adapters.transformers.models import suppress_overlaps

    found = [("cup", 0.5, (0, 0, 10, 10)), ("cup", 0.9, (1, 0, 11, 10)), ("bowl", 0.4, (0, 0, 10, 10)),
             ("cup", 0.7, (30, 30, 40, 40)), ("cup", 0.6, (5, 0, 15, 10))]
    assert suppress_overlaps(found, 0.5) == [("cup", 0.9, (1, 0, 11, 10)), ("cup", 0.7, (30, 30, 40, 40)),
                                             ("cup", 0.6, (5, 0, 15, 10)), ("bowl", 0.4, (0, 0, 10, 10))]
    assert len(suppress_overlaps(found, 0.2)) == 3 and len(suppress_overlaps(found, 1.0)) == 5


def test_names_are_cleaned_and_the_same_frame_gives_the_same_segments(models):
    langsam = segmenter(models, box_threshold=0.0, max_instances=4)
    observation = frame(seed=3)
    first = langsam.segment(observation, ["Counter.Top", "counter top", " "])
    again = langsam.segment(observation, ["counter top"])
    assert {s.name for s in first} == {"counter top"}
    assert [(s.name, s.box, s.score) for s in first] == [(s.name, s.box, s.score) for s in again]
    assert all(np.array_equal(a.mask, b.mask) for a, b in zip(first, again, strict=True))
    assert langsam.segment(observation, []) == [] and langsam.segment(observation, ["", "."]) == []


def test_many_names_are_split_into_prompts_that_fit(models):
    langsam = segmenter(models, box_threshold=0.0, nms_iou=1.0, max_instances=1000)
    names = [f"thing number {i}" for i in range(40)]  # ~160 tokens: more than the tiny model's 64
    chunks = langsam._prompt_chunks(names)
    assert len(chunks) > 1 and [n for chunk in chunks for n in chunk] == names
    assert {name for name, _, _ in langsam.ground(frame(), names)} <= set(names)


def test_bad_frames_and_folders_are_refused(models, tmp_path):
    from hsgon_local.adapters.transformers.models import FrameError, TransformersModelError

    langsam = segmenter(models)
    grey = frame()
    grey.rgb = grey.rgb[..., 0]
    with pytest.raises(FrameError, match=r"\(H, W, 3\) uint8"):
        langsam.segment(grey, ["cup"])
    floats = frame()
    floats.rgb = floats.rgb.astype(np.float32)
    with pytest.raises(FrameError):
        langsam.segment(floats, ["cup"])
    with pytest.raises(TransformersModelError, match="not sam or sam2"):
        segmenter({"grounding": models["grounding"], "x": models["blip"]}, "x")
    with pytest.raises(TransformersModelError, match="not grounding-dino"):
        segmenter({"grounding": models["sam"], "sam": models["sam"]}, "sam")
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "sam"}))
    with pytest.raises(TransformersModelError, match=str(tmp_path)) as info:  # a config without weights
        segmenter({"grounding": models["grounding"], "x": tmp_path}, "x")
    assert "\n" not in str(info.value)
    with pytest.raises(TransformersModelError, match="does not exist"):
        segmenter({"grounding": models["grounding"], "x": tmp_path / "nothing-here"}, "x")
    (tmp_path / "empty").mkdir()
    with pytest.raises(TransformersModelError, match="no config.json"):
        segmenter({"grounding": models["grounding"], "x": tmp_path / "empty"}, "x")
    (tmp_path / "empty" / "config.json").write_text("{not json")
    with pytest.raises(TransformersModelError, match="not readable JSON"):
        segmenter({"grounding": models["grounding"], "x": tmp_path / "empty"}, "x")


# ---------------------------------------------------------------- BLIP


def test_blip_text_encoder_rows_are_unit_and_deterministic(models):
    from hsgon_local.adapters.transformers.models import BlipTextEncoder

    for kind in ("blip", "blip-model"):
        encoder = BlipTextEncoder(models[kind])
        assert isinstance(encoder, TextEncoder) and encoder.dim == 16
        rows = encoder.encode(["mug", "a long name of a kitchen counter top", "mug"])
        assert rows.shape == (3, 16) and rows.dtype == np.float32
        assert np.allclose(np.linalg.norm(rows, axis=1), 1.0, atol=1e-5)
        assert np.array_equal(rows[0], rows[2]) and not np.allclose(rows[0], rows[1])
        alone = BlipTextEncoder(models[kind]).encode(["a long name of a kitchen counter top"])
        assert np.allclose(alone[0], rows[1], atol=1e-5)  # padding in a batch does not change a text's row
        assert encoder.encode([]).shape == (0, 16)


def test_blip_image_encoder_rows_per_box(models):
    from hsgon_local.adapters.transformers.models import BlipImageEncoder, BoxError

    encoder = BlipImageEncoder(models["blip"])
    assert isinstance(encoder, ImageEncoder)
    observation = frame(90, 60, seed=1)
    rows = encoder.encode_images(observation, [(0, 0, 45, 60), (45, 0, 90, 60), (0.0, 0.0, 45.0, 60.0)])
    assert rows.shape == (3, 16) and np.allclose(np.linalg.norm(rows, axis=1), 1.0, atol=1e-5)
    assert np.allclose(rows[0], rows[2]) and not np.allclose(rows[0], rows[1])
    assert encoder.encode_images(observation, []).shape == (0, 16)
    for bad in [(100, 100, 120, 120), (30, 30, 30, 50), (10, 10, 5, 5), (0, 0, float("nan"), 10), (1, 2, 3)]:
        with pytest.raises(BoxError):
            encoder.encode_images(observation, [bad])


# ---------------------------------------------------------------- the image embedding in association


def local_mug(embedding: np.ndarray, dx: float = 0.0) -> LocalSceneGraph:
    points = np.array([[0.0 + dx + x, 0.9 + y, 1.0] for x in (0.0, 0.02, 0.04) for y in (0.0, 0.02, 0.04)])
    return LocalSceneGraph([LocalObject("mug", (0, 0, 10, 10), PointCloud.of(points), None, embedding)], [], {})


def test_image_embeddings_decide_association(models):
    """Two views of the same label and overlapping points: one node while their crops' embeddings agree,
    two when the cosine falls below the graph's gate."""
    from hsgon_local.adapters.transformers.models import BlipImageEncoder

    encoder = BlipImageEncoder(models["blip"])
    observation = frame(90, 60, seed=2)
    same, shifted = encoder.encode_images(observation, [(10, 10, 40, 40), (11, 10, 41, 40)])
    assert float(same @ shifted) >= OBJECT_MATCH_COSINE
    graph = HierarchicalSceneGraph()
    graph.merge(local_mug(same))
    graph.merge(local_mug(shifted, dx=0.01))
    assert len(graph.objects) == 1

    other = np.linalg.qr(np.stack([same, np.random.default_rng(0).normal(size=16)]).T)[0][:, 1].astype(np.float32)
    assert float(same @ other) < OBJECT_MATCH_COSINE  # a different-looking mug right beside it
    graph = HierarchicalSceneGraph()
    graph.merge(local_mug(same))
    graph.merge(local_mug(other, dx=0.01))
    assert len(graph.objects) == 2


# ---------------------------------------------------------------- run configs and missing pieces


def place(folder: Path, models_dir: Path, name: str) -> None:
    import shutil

    shutil.copytree(folder, models_dir / name / name)  # $HSGON_MODELS_DIR/<name>/<file>; the file is the folder


def test_configs_build_from_registry_names(models, monkeypatch, tmp_path):
    from hsgon_local.adapters.transformers.config import BlipImageConfig, BlipTextConfig, LangSamConfig

    from hsgon_local.config.adapter_registry import BuildContext
    from hsgon_local.config.run_config import adapter_class

    for name, kind in [("grounding-dino-tiny", "grounding"), ("sam2-hiera-tiny", "sam2"), ("blip-itm-base-coco", "blip")]:
        place(models[kind], tmp_path, name)
    monkeypatch.setenv("HSGON_MODELS_DIR", str(tmp_path))
    assert adapter_class("langsam", "segmenter") is LangSamConfig
    assert adapter_class("blip-text", "text_encoder") is BlipTextConfig
    langsam = LangSamConfig(box_threshold=0.0).build(BuildContext())
    assert langsam.sam_kind == "sam2" and len(langsam.segment(frame(), ["cup"])) >= 1
    assert BlipTextConfig().build(BuildContext()).encode(["cup"]).shape == (1, 16)
    assert BlipImageConfig().build(BuildContext()).encode_images(frame(), [(0, 0, 10, 10)]).shape == (1, 16)
    by_path = LangSamConfig(grounding_model=str(models["grounding"]), sam_model=str(models["sam"]))
    assert by_path.build(BuildContext()).sam_kind == "sam"
    assert LangSamConfig().label() == "langsam (grounding-dino-tiny + sam2-hiera-tiny)"
    with pytest.raises(UserError, match="box_threshold"):
        LangSamConfig(box_threshold=1.5).build(BuildContext())


@pytest.mark.parametrize("field, name", [("grounding_model", "grounding-dino-tiny"), ("sam_model", "sam2-hiera-tiny")])
def test_missing_weights_is_one_line_naming_the_registry_entry(models, monkeypatch, tmp_path, field, name):
    from hsgon_local.adapters.transformers.config import BlipTextConfig, LangSamConfig

    from hsgon_local.config.adapter_registry import BuildContext

    monkeypatch.setenv("HSGON_MODELS_DIR", str(tmp_path))
    monkeypatch.setenv("HSGON_SHARED", str(tmp_path / "no-shared"))
    other = "sam_model" if field == "grounding_model" else "grounding_model"
    present = {"grounding_model": models["grounding"], "sam_model": models["sam2"]}[other]
    with pytest.raises(UserError) as info:
        LangSamConfig(**{other: str(present)}).build(BuildContext())
    message = str(info.value)
    assert "\n" not in message and name in message and "huggingface.co" in message
    with pytest.raises(UserError) as info:
        BlipTextConfig().build(BuildContext())
    assert "\n" not in str(info.value) and "blip-itm-base-coco" in str(info.value)
    with pytest.raises(UserError, match=r"does not exist"):
        LangSamConfig(grounding_model=str(tmp_path / "gone/"), sam_model=str(present)).build(BuildContext())


def test_missing_packages_name_the_extra(monkeypatch, models):
    from hsgon_local.adapters.transformers.models import BlipTextEncoder, LangSamSegmenter

    monkeypatch.setitem(sys.modules, "transformers", None)
    with pytest.raises(MissingDependencyError) as info:
        LangSamSegmenter(models["grounding"], models["sam"])
    assert "\n" not in str(info.value) and "hsgon-local[transformers]" in str(info.value)
    monkeypatch.setitem(sys.modules, "torch", None)
    with pytest.raises(MissingDependencyError, match=r"torch is not installed .*hsgon-local\[transformers\]"):
        BlipTextEncoder(models["blip"])
