"""The one perception pipeline (detect -> name -> segment): the agent and ``hsgon perceive`` run it alike, so on a
real AI2-THOR frame they find the same detections, workspace names and segments."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import SHARED, skip_or_fail
from PIL import Image

from hsgon_local.perception.pipeline import PerceivedFrame, Perception, PerceptionPipeline, within_range
from hsgon_local.types import Detection, Intrinsics, Observation, Pose, Segment
from hsgon_local.types.timing import Timer

FRAMES = SHARED / "ithor" / "frames"


SCENE = "FloorPlan2"  # of the three real frames, the one with most to find: six detections, two counter segments


def _frame_and_pose() -> tuple[np.ndarray, Pose]:
    index = FRAMES / "frames_index.json"
    if not index.is_file():
        skip_or_fail(f"real AI2-THOR frames index {index} is missing")
    entry = next(e for e in json.loads(index.read_text()) if e["scene"] == SCENE)
    camera = entry["camera_position"]
    with Image.open(FRAMES / entry["file"]) as image:
        rgb = np.asarray(image.convert("RGB"))
    return rgb, Pose(camera["x"], 0.0, camera["z"], entry["camera_yaw_deg"], entry["camera_pitch_horizon_deg"])


def _brief(frame_detections: list[Detection], names: dict[int, str], segments: list[Segment]) -> dict:
    return {"detections": [(d.label, tuple(d.box), round(float(d.score), 6)) for d in frame_detections],
            "names": dict(names),
            "segments": [(s.name, tuple(s.box), int(s.mask.sum())) for s in segments]}


def test_the_agent_and_hsgon_perceive_see_the_same_on_a_real_frame(ithor_scenes) -> None:
    pytest.importorskip("onnxruntime", reason="CenterNet runs on onnxruntime (extra onnx)")
    from hsgon_local.agent.assembly import make_agent
    from hsgon_local.cli.perceive import perceive, scene_observation
    from hsgon_local.config.run_config import make_run_config
    from hsgon_local.envs.offline import OfflineEnvironment

    config = make_run_config("local", perception="models")
    try:
        from hsgon_local.agent.assembly import make_backend

        backend = make_backend(config)
    except Exception as exc:  # noqa: BLE001 - a model file that is not installed: skip (fail under CI)
        skip_or_fail(f"the models perception preset can't be built here: {exc}")
    rgb, pose = _frame_and_pose()
    observation = scene_observation(SCENE, config, rgb, Intrinsics(rgb.shape[1], rgb.shape[0], 90.0), pose)

    cli = perceive(config, observation)  # what `hsgon perceive` prints and draws

    agent = make_agent(backend)
    env = OfflineEnvironment(ithor_scenes)
    env.reset(SCENE)
    agent.reset("apple", env.grid)
    seen: list[PerceivedFrame] = []
    run = agent.pipeline.perceive
    agent.pipeline.perceive = lambda *a, **k: seen.append(run(*a, **k)) or seen[-1]  # type: ignore[method-assign]
    agent.integrate(observation)

    (frame,) = seen
    assert _brief(frame.detections, frame.names, frame.segments) == _brief(cli.detections, cli.names, cli.segments)
    assert len(frame.detections) >= 3 and "countertop" in frame.names.values() and len(frame.segments) >= 2
    assert set(cli.seconds) == {"detect", "lvlm", "segment"}
    assert {o.name for o in agent.graph.objects.values()} <= {d.label for d in frame.detections}


class _Role:
    """A detector, LVLM and segmenter at once, recording what each role was handed."""

    name = "fake"

    def __init__(self, keyed: bool = False) -> None:
        self.calls: list[tuple] = []
        self.remembered: dict[str, str] = {}
        if keyed:
            self.remember = lambda key, workspace: self.remembered.setdefault(key, workspace)

    def detect(self, observation: Observation) -> list[Detection]:
        self.calls.append(("detect", float(observation.depth.max())))
        return [Detection("cup", (0, 0, 2, 2)), Detection("bowl", (2, 2, 4, 4))]

    def infer(self, observation, detections, instance_keys=None) -> dict[int, str]:
        self.calls.append(("infer", len(detections), instance_keys))
        return {0: "countertop"}

    def segment(self, observation, names) -> list[Segment]:
        self.calls.append(("segment", tuple(names)))
        return [Segment("countertop", (0, 0, 4, 4), np.ones((4, 4), bool))]


def _observation() -> Observation:
    depth = np.full((4, 4), 5.0, np.float32)
    depth[0, 0] = 0.5
    return Observation(np.zeros((4, 4, 3), np.uint8), depth, Pose(0.0, 0.9, 0.0), Intrinsics(4, 4, 90.0))


def test_the_pipeline_cuts_depth_to_the_range_times_each_role_and_counts_queries() -> None:
    role, timer = _Role(), Timer()
    frame = PerceptionPipeline(Perception(role, role, role), timer).perceive(_observation(), depth_range=1.2)
    assert role.calls == [("detect", 0.5), ("infer", 2, None), ("segment", ("countertop",))]  # every role within 1.2 m
    assert float(frame.observation.depth.max()) == 0.5 and frame.names == {0: "countertop"}
    assert frame.counters == {"detect": {"frames": 1.0, "detections": 2.0}, "lvlm": {"objects": 2.0},
                              "segment": {"queries": 1.0, "segments": 1.0}}
    assert list(timer.totals()) == ["detect", "lvlm", "segment"]
    assert within_range(_observation(), None).depth.max() == 5.0


def test_a_keyed_lvlm_is_asked_with_the_callers_instance_keys_and_others_never() -> None:
    keyed = _Role(keyed=True)
    pipeline = PerceptionPipeline(Perception(keyed, keyed, keyed))
    assert pipeline.keyed is keyed
    asked: list[int] = []

    def keys(observation: Observation, detections) -> list[str | None]:
        asked.append(len(detections))
        return ["obj_0", None]

    pipeline.perceive(_observation(), instance_keys=keys)
    assert asked == [2] and ("infer", 2, ["obj_0", None]) in keyed.calls
    plain = _Role()
    PerceptionPipeline(Perception(plain, plain, plain)).perceive(_observation(), instance_keys=keys)
    assert asked == [2] and ("infer", 2, None) in plain.calls  # an LVLM without keys: the callback is never asked
