"""benchmarks/lvlm_queries.py: the LVLM query accounting on built episodes (the real agent, adapter and instance
cache; the model faked with the oracle's answers), and its command line's refusals."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from hsgon_local.envs.offline import OfflineEnvironment
from hsgon_local.evaluation.episodes import load_episodes
from hsgon_local.evaluation.runner import SETTINGS, run_episode
from hsgon_local.world.scenes import load_scenes

BENCHMARKS = Path(__file__).resolve().parents[2] / "benchmarks"
sys.path.insert(0, str(BENCHMARKS))
import lvlm_queries  # noqa: E402 - benchmarks/ is not a package

SPEC = load_episodes(lvlm_queries.EPISODES)[1]  # FloorPlan1/Lettuce of the committed room set


@pytest.fixture(scope="module")
def model_file(tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("vlm") / "fake.gguf"
    path.write_bytes(b"GGUF" + bytes(4096))
    return str(path)


def episode(mode: str, model_file: str, setting: str = "unconstrained"):
    agent, tap = lvlm_queries.make_agent(mode, model_file)
    result = run_episode(OfflineEnvironment(load_scenes(None)), agent, SPEC, SETTINGS[setting])
    return result, agent, tap


@pytest.mark.parametrize("setting", ["unconstrained", "constrained"])
def test_batching_costs_one_query_per_frame_with_an_instance_not_yet_named(model_file, setting):
    batched, batched_agent, batched_tap = episode("batched", model_file, setting)
    per_object, per_object_agent, per_object_tap = episode("per_object", model_file, setting)
    # the same answers, so the same walk and graph: only the number of model calls differs
    assert batched.steps == per_object.steps and batched.graph == per_object.graph
    assert batched_tap.asked_boxes == per_object_tap.asked_boxes > 0
    assert batched.timing["lvlm"]["requests"] == batched_tap.frames_asked == batched_tap.llama.calls
    assert per_object.timing["lvlm"]["requests"] == per_object_tap.asked_boxes == per_object_tap.llama.calls
    assert batched_tap.frames_asked < per_object_tap.asked_boxes  # frames name several new instances at once
    lvlm = batched.timing["lvlm"]
    assert lvlm["cache_hits"] + batched_tap.asked_boxes == lvlm["objects"]  # every sighting asked or cached
    assert set(batched.graph) and all(name.split("(")[0] for name in batched.graph)


def test_the_report_counts_what_the_runs_counted(model_file, tmp_path):
    env = OfflineEnvironment(load_scenes(None))
    runs = [lvlm_queries.run_mode(mode, "unconstrained", [SPEC], env, model_file) for mode in lvlm_queries.MODES]
    text = lvlm_queries.report(runs, [SPEC], "python benchmarks/lvlm_queries.py")
    per_object, batched = (run.episodes[0] for run in runs)
    ratio = batched.queries / per_object.queries
    assert f"| unconstrained | batched | {batched.queries:.2f} | {batched.frames_asked:.2f} |" in text
    assert f"| {ratio:.2f} |" in text and "FloorPlan1" in text


@pytest.mark.parametrize(("argv", "needle"), [(["--every", "0"], "--every"), (["--settings", "indoors"], "--settings"),
                                              (["--settings", ","], "--settings")])
def test_bad_options_are_refused_before_any_episode(argv, needle, capsys):
    with pytest.raises(SystemExit) as exc:
        lvlm_queries.main(argv)
    assert exc.value.code == 2 and needle in capsys.readouterr().err
