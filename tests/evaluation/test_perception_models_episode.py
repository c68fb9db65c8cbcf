"""``--perception models`` end to end on the local backend (CenterNet boxes, the support namer, the
depth-plane segmenter with the namer's fitted surfaces, MiniLM): episodes on a demo scene and on a
real iTHOR scene run, and the graph the agent builds holds workspaces with objects on them.

The offline world's frames are flat-shaded boxes, so CenterNet's labels are often wrong (kites and
umbrellas): these tests check that the stack builds workspaces and reports, not that it succeeds."""

from __future__ import annotations

import pytest
from conftest import skip_or_fail

from hsgon_local.agent.assembly import Backend, make_backend
from hsgon_local.config.run_config import make_run_config
from hsgon_local.evaluation.runner import EpisodeResult, EpisodeSpec
from hsgon_local.evaluation.runs import make_environment, run_configured_episode
from hsgon_local.types.errors import UserError

# what the support namer can answer: its surface names and the furniture words (adapters/depth/support.py)
NAMER_WORDS = {"floor", "shelf", "dresser", "desk", "side table", "countertop", "table", "dining table", "bed", "sofa",
               "chair", "bench", "toilet", "sink", "fridge", "microwave", "television"}


@pytest.fixture(scope="module")
def backend() -> Backend:
    config = make_run_config("local", "semantic", "models")
    try:
        return make_backend(config)
    except (UserError, ImportError) as exc:  # onnxruntime, the CenterNet weights or MiniLM absent
        skip_or_fail(f"--perception models is not available here: {exc}")


def episode(backend: Backend, scene: str, target: str) -> EpisodeResult:
    env = make_environment(backend.config.environment)
    return run_configured_episode(env, backend, EpisodeSpec(scene, target, f"{scene}/{target}"))


def workspace_name(node: str) -> str:
    return node.rsplit("(", 1)[0]


def assert_workspaces_with_objects(result: EpisodeResult) -> None:
    assert result.steps and result.queries.get("frames", 0) > 0
    assert result.graph, "the graph holds no workspace"
    assert {workspace_name(node) for node in result.graph} <= NAMER_WORDS
    assert any(objects for objects in result.graph.values()), "no object is on a workspace"
    # the agent heads for a workspace it built, not only for unexplored space
    goals = [step["goal"]["name"] for step in result.steps if step["kind"] == "workspace"]
    assert goals and set(goals) <= {workspace_name(node) for node in result.graph}


def test_demo_kitchen_bread(backend: Backend) -> None:
    result = episode(backend, "DemoKitchen", "Bread")
    assert_workspaces_with_objects(result)
    again = episode(backend, "DemoKitchen", "Bread")
    assert again.to_json(with_timing=False) == result.to_json(with_timing=False)  # same inputs, same episode


def test_ithor_floorplan1_kettle(backend: Backend) -> None:
    result = episode(backend, "FloorPlan1", "Kettle")
    assert_workspaces_with_objects(result)
