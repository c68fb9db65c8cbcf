"""A robot integrator imports only what it uses: ``from hsgon_local.robot import RobotAgent`` loads no benchmark,
evaluation, world, environment, CLI or adapter module, and building one from a run configuration loads the
adapter configs that run names and no other (each case in a fresh interpreter, listing ``sys.modules``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
NEVER = ("hsgon_local.bench", "hsgon_local.evaluation", "hsgon_local.world", "hsgon_local.envs", "hsgon_local.cli")

IMPORT_ONLY = """
import json, sys
from hsgon_local.robot import RobotAgent
print(json.dumps(sorted(m for m in sys.modules if m.startswith("hsgon_local"))))
"""

BUILT = """
import json, sys
import numpy as np
from hsgon_local.robot import RobotAgent
from hsgon_local.config.run_config import make_run_config

class Encoder:
    name = "constant"
    def encode(self, texts):
        return np.full((len(texts), 4), 0.5, dtype=np.float32)

robot = RobotAgent(make_run_config("local", "nearest", "oracle"), text_encoder=Encoder())
print(json.dumps(sorted(m for m in sys.modules if m.startswith("hsgon_local"))))
"""


def loaded(code: str) -> list[str]:
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    return json.loads(done.stdout.splitlines()[-1])


def test_importing_the_robot_api_loads_no_benchmark_evaluation_truth_cli_or_adapter() -> None:
    modules = loaded(IMPORT_ONLY)
    assert "hsgon_local.robot.agent" in modules and "hsgon_local.agent.hsgon_agent" in modules
    assert [m for m in modules if m.startswith((*NEVER, "hsgon_local.adapters"))] == []
    assert [m for m in modules if m.startswith("hsgon_local.config.")] == [
        "hsgon_local.config.adapter_registry", "hsgon_local.config.profiles", "hsgon_local.config.run_config"]
    assert "hsgon_local.robot.serve" not in modules and "hsgon_local.robot.serve_http" not in modules


def test_a_built_robot_loads_the_adapter_configs_its_run_names_and_no_other() -> None:
    modules = loaded(BUILT)  # oracle perception, MiniLM named (its encoder handed in), the nearest ranker
    assert [m for m in modules if m.startswith(NEVER)] == []
    configs = [m for m in modules if m.endswith(".config") and m != "hsgon_local.config"]
    assert configs == ["hsgon_local.adapters.onnx.config", "hsgon_local.adapters.oracle.config",
                       "hsgon_local.ranking.config"]
    adapters = [m for m in modules if m.startswith("hsgon_local.adapters.") and not m.endswith(".config")]
    assert adapters == ["hsgon_local.adapters.onnx", "hsgon_local.adapters.oracle",
                        "hsgon_local.adapters.oracle.perception"]  # MiniLM's code is not loaded: not built
