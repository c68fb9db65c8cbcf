"""``hsgon perceive``: the perception roles on one real AI2-THOR frame (CenterNet, the support namer,
the depth-plane segmenter), depth rendered from the frame's recorded pose or read from a file, the
overlay picture, and every bad input refused with exit 2 before a model loads."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED, skip_or_fail
from PIL import Image

from hsgon_local.cli import EXIT_BAD_INPUT, main
from hsgon_local.types import Intrinsics, Pose
from hsgon_local.world.render import Renderer

FRAMES = SHARED / "ithor" / "frames"


@pytest.fixture(scope="module")
def floorplan1(ithor_path: Path) -> dict:
    """The FloorPlan1 frame's entry of frames_index.json, with its --pose argument."""
    pytest.importorskip("onnxruntime", reason="CenterNet runs on onnxruntime (extra onnx)")
    index = FRAMES / "frames_index.json"
    if not index.is_file():
        skip_or_fail(f"real AI2-THOR frames index {index} is missing")
    entry = next(e for e in json.loads(index.read_text()) if e["scene"] == "FloorPlan1")
    camera = entry["camera_position"]
    pose = f"{camera['x']},{camera['z']},{entry['camera_yaw_deg']},{entry['camera_pitch_horizon_deg']}"
    return {**entry, "image": str(FRAMES / entry["file"]), "pose": pose, "scenes": str(ithor_path)}


def perceive(capsys, *args: str) -> tuple[int, str, str]:
    code = main(["perceive", *args])
    out, err = capsys.readouterr()
    return code, out, err


def report_of(capsys, *args: str) -> dict:
    code, out, err = perceive(capsys, *args, "--json")
    assert code == 0, err
    return json.loads(out)


def aabb_distance(point: list[float], low: np.ndarray, high: np.ndarray) -> float:
    p = np.asarray(point)
    return float(np.linalg.norm(np.maximum(0.0, np.maximum(low - p, p - high))))


def test_the_fridge_is_found_where_it_stands(capsys, floorplan1, ithor_scenes, tmp_path) -> None:
    report = report_of(capsys, floorplan1["image"], "--scene", "FloorPlan1", "--pose", floorplan1["pose"],
                       "--scenes", floorplan1["scenes"], "--out", str(tmp_path / "pictures"))
    assert report["adapters"] == {"detector": "centernet-onnx", "lvlm": "support", "segmenter": "depth-plane"}
    assert (report["width"], report["height"]) == (floorplan1["width"], floorplan1["height"])
    fridges = [d for d in report["detections"] if d["label"] == "refrigerator"]
    assert fridges, report["detections"]
    (fridge,) = ithor_scenes["FloorPlan1"].objects_of_type("Fridge")
    assert min(aabb_distance(d["position"], fridge.aabb_min, fridge.aabb_max) for d in fridges) <= 0.5
    assert fridges[0]["workspace"] == "floor"  # cut off by the frame's bottom: furniture stands on the floor
    assert set(report["seconds"]) >= {"detect", "lvlm"}
    overlay = Path(report["overlay"])
    assert overlay.parent == tmp_path / "pictures" and overlay.is_file()
    with Image.open(overlay) as picture:
        assert picture.size == (floorplan1["width"], floorplan1["height"]) and picture.mode == "RGB"
        # the box is drawn: the fridge box's left edge is yellow
        x1, y1, _, y2 = fridges[0]["box"]
        assert picture.getpixel((x1, (y1 + y2) // 2)) == (255, 255, 0)


def test_a_depth_file_gives_what_the_rendered_depth_gives(capsys, floorplan1, ithor_scenes, tmp_path) -> None:
    scene = ithor_scenes["FloorPlan1"]
    x, z, yaw, horizon = (float(v) for v in floorplan1["pose"].split(","))
    intrinsics = Intrinsics(floorplan1["width"], floorplan1["height"], 90.0)
    depth = Renderer(scene, intrinsics).render(Pose(x, scene.agent_start.y, z, yaw, horizon)).depth
    np.save(tmp_path / "depth.npy", depth.astype(np.float32))
    Image.fromarray(np.round(depth * 1000).astype(np.uint16)).save(tmp_path / "depth.png")
    rendered = report_of(capsys, floorplan1["image"], "--scene", "FloorPlan1", "--pose", floorplan1["pose"],
                         "--scenes", floorplan1["scenes"])
    from_npy = report_of(capsys, floorplan1["image"], "--depth", str(tmp_path / "depth.npy"), "--pose",
                         floorplan1["pose"])
    assert from_npy["detections"] == rendered["detections"]  # the same agent height: AI2-THOR's default
    assert from_npy["segments"] == rendered["segments"]
    from_png = report_of(capsys, floorplan1["image"], "--depth", str(tmp_path / "depth.png"), "--pose",
                         floorplan1["pose"])
    for a, b in zip(from_png["detections"], rendered["detections"], strict=True):
        assert a["label"] == b["label"] and np.allclose(a["position"], b["position"], atol=0.01)


def test_without_depth_detections_only(capsys, floorplan1) -> None:
    code, out, err = perceive(capsys, floorplan1["image"])
    assert code == 0, err
    assert "refrigerator" in out and "depth none" in out and "Workspace names: none" in out


# ---------------------------------------------------------------- bad input: exit 2 before any model loads


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("inputs")
    Image.fromarray(np.zeros((32, 48, 3), np.uint8)).save(folder / "frame.png")
    (folder / "text.png").write_text("not an image")
    np.save(folder / "small.npy", np.ones((16, 48), np.float32))
    np.save(folder / "nan.npy", np.full((32, 48), np.nan, np.float32))
    np.save(folder / "negative.npy", -np.ones((32, 48), np.float32))
    np.save(folder / "millimetres.npy", np.full((32, 48), 2500.0, np.float32))
    np.save(folder / "strings.npy", np.array([["a"] * 48] * 32))
    Image.fromarray(np.zeros((32, 48), np.uint8)).save(folder / "eight_bit.png")
    (folder / "depth.txt").write_text("1 2 3")
    (folder / "a_file").write_text("")
    Image.new("RGB", (4100, 4100)).save(folder / "huge.png")
    return {p.name: p for p in folder.iterdir()}


BAD_INPUTS = [
    (["missing.png"], "IMAGE"),
    (["."], "IMAGE"),
    (["text.png"], "IMAGE"),
    (["huge.png"], "4096"),
    (["frame.png", "--depth", "small.npy"], "--depth"),
    (["frame.png", "--depth", "nan.npy"], "--depth"),
    (["frame.png", "--depth", "negative.npy"], "--depth"),
    (["frame.png", "--depth", "millimetres.npy"], "millimetres"),
    (["frame.png", "--depth", "strings.npy"], "--depth"),
    (["frame.png", "--depth", "eight_bit.png"], "16-bit"),
    (["frame.png", "--depth", "depth.txt"], "--depth"),
    (["frame.png", "--depth", "nowhere.npy"], "--depth"),
    (["frame.png", "--scene", "FloorPlan1"], "--pose"),
    (["frame.png", "--scene", "FloorPlan1", "--pose", "0,0", "--depth", "small.npy"], "--scene and --depth"),
    (["frame.png", "--scene", "NoSuchScene", "--pose", "0,0"], "NoSuchScene"),
    (["frame.png", "--out", "a_file"], "--out"),
    (["frame.png", "--pose", "0,0"], "--depth FILE or --scene"),
    (["frame.png", "--detector", "ultralytics", "--detector-model", "nowhere.pt"], "nowhere.pt does not exist"),
    (["frame.png", "--detector-model", "a_file"], "--detector-model: 'a_file' is not a model in the registry"),
    (["frame.png", "--width", "64"], "--width"),
    (["frame.png", "--fov", "0"], "--fov"),
    (["frame.png", "--perception", "oracle", "--detector-threshold", "0.5"], "--detector-threshold"),
]


@pytest.mark.parametrize(("args", "named"), BAD_INPUTS, ids=[" ".join(a) for a, _ in BAD_INPUTS])
def test_bad_input_is_refused_naming_it(capsys, files, monkeypatch, args, named) -> None:
    monkeypatch.chdir(next(iter(files.values())).parent)
    code, out, err = perceive(capsys, *args)
    assert code == EXIT_BAD_INPUT, err
    assert named in err and "Traceback" not in err and out == ""


@pytest.mark.parametrize("pose", ["1", "a,b", "1,2,3,4,5", "nan,0", "0,0,0,95", "1e9,0"])
def test_a_bad_pose_is_refused_by_the_parser(capsys, files, pose) -> None:
    with pytest.raises(SystemExit) as stop:
        main(["perceive", str(files["frame.png"]), "--pose", pose])
    assert stop.value.code == EXIT_BAD_INPUT
    assert "--pose" in capsys.readouterr().err
