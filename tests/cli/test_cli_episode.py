"""``hsgon episode`` on the built-in demo scenes: JSON output, reproducible result files,
pictures, and one-line errors with exit code 2."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from PIL import Image

from hsgon_local.cli import EXIT_BAD_INPUT, main

pytest.importorskip("onnxruntime", reason="the episode command's default backend embeds names with MiniLM")
pytest.importorskip("tokenizers")


@pytest.fixture(autouse=True)
def demo_scenes(monkeypatch):
    """The built-in demo scenes, whatever the caller's environment says."""
    monkeypatch.delenv("HSGON_ITHOR_SCENES", raising=False)


def test_episode_json(capsys):
    code = main(["episode", "--scene", "DemoKitchen", "--target", "Bread", "--json"])
    out, err = capsys.readouterr()
    assert code == 0, err
    record = json.loads(out)
    assert record["scene"] == "DemoKitchen" and record["target"] == "Bread"
    assert isinstance(record["success"], bool)
    assert 0.0 <= record["spl"] <= 1.0
    assert 1 <= record["num_steps"] == len(record["steps"]) <= 5
    assert record["setting"] == "constrained" and record["ranker"] == "semantic"
    assert record["backend"]["text_encoder"] == "minilm" and record["backend"]["detector"] == "oracle-detector"
    assert record["provenance"]["config"]["backend"] == "local"
    # the radius rule (the default): every movement ends within 1.2 m straight-line of where it began
    assert record["provenance"]["config"]["protocol"]["constrained_rule"] == "radius"
    ends = [step["position"] for step in record["steps"]]
    assert all(math.dist(a, b) <= 1.2 + 1e-6 for a, b in zip(ends, ends[1:], strict=False))
    if record["success"]:
        assert record["steps"][-1]["distance_to_target"] <= 1.2
        assert record["spl"] == pytest.approx(min(1.0, record["shortest_path"] / record["path_length"]), abs=1e-5)
    else:
        assert record["spl"] == 0.0 and record["num_steps"] == 5


def test_episode_story(capsys):
    assert main(["episode", "--scene", "DemoKitchen", "--target", "Bread"]) == 0
    out = capsys.readouterr().out
    assert out.startswith("Looking for Bread in DemoKitchen")
    assert "Step 1:" in out and "SPL" in out and "Graph: " in out


def test_out_file_is_byte_identical_across_runs(tmp_path, capsys):
    a, b = tmp_path / "a" / "result.json", tmp_path / "b.json"
    for path in (a, b):
        assert main(["episode", "--scene", "DemoBedroom", "--target", "Laptop", "--ranker", "random", "--seed", "4",
                     "--out", str(path)]) == 0
    capsys.readouterr()
    assert a.read_bytes() == b.read_bytes()
    record = json.loads(a.read_text())
    assert "seconds" not in record and "timing" not in record
    assert record["scene"] == "DemoBedroom" and record["ranker"] == "random"


def test_viz_writes_two_pictures(tmp_path, capsys):
    folder = tmp_path / "viz"
    assert main(["episode", "--scene", "DemoKitchen", "--target", "Bread", "--viz", str(folder)]) == 0
    capsys.readouterr()
    pictures = sorted(folder.glob("*.png"))
    assert [p.name for p in pictures] == ["DemoKitchen_Bread_semantic_constrained_graph.png",
                                          "DemoKitchen_Bread_semantic_constrained_map.png"]
    for picture in pictures:
        with Image.open(picture) as image:
            image.load()
            pixels = np.asarray(image.convert("RGB"))
        assert pixels.shape[0] > 50 and pixels.shape[1] > 50
        assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 5  # not blank
        assert pixels.std() > 5


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--scene", "NoSuchRoom", "--target", "Bread"], "NoSuchRoom"),
        (["--scene", "DemoKitchen", "--target", "Unicorn"], "Unicorn"),
        (["--scene", "DemoKitchen", "--target", "Bed"], "'Bed' is not in scene DemoKitchen"),
    ],
)
def test_bad_input_is_exit_2_with_one_line(capsys, argv, needle):
    code = main(["episode", *argv])
    out, err = capsys.readouterr()
    assert code == EXIT_BAD_INPUT == 2
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("hsgon: error: ")
    assert needle in lines[0]
    assert "Traceback" not in err


def test_unknown_scene_with_wrong_case_gets_a_hint(capsys):
    assert main(["episode", "--scene", "demokitchen", "--target", "Bread"]) == 2
    assert "Did you mean 'DemoKitchen'" in capsys.readouterr().err


def test_bad_image_size_is_exit_2(capsys):
    code = main(["episode", "--scene", "DemoKitchen", "--target", "Bread", "--width", "0"])
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1
