"""What tests/test_remote_agent.py and bench/bench_remote_agent.py share to run the example: the same policy as an
in-process feudalnav Agent (this module, unlike server.py, imports feudalnav), and the command that runs server.py
in an interpreter where feudalnav cannot be imported."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from policy import DepthWalker  # noqa: E402

from services.agents import Action, AgentSpec, Capabilities, Observation, OptionSpec  # noqa: E402

SERVER = Path(__file__).resolve().parent / "server.py"
# server.py's OPTIONS, as OptionSpecs
OPTIONS = (OptionSpec("stop_probability", float, 0.02, "chance of stopping at each step", minimum=0.0, maximum=1.0),
           OptionSpec("clearance_m", float, 0.6, "turn when the way ahead is closer (m)", minimum=0.0, exclusive_minimum=True))
# -I -S: no site processing, so neither the project's editable install nor PYTHONPATH is seen; only the folders of the
# two packages the example needs are put on the path, and the launcher checks the project stays out of reach
LAUNCHER = """
import importlib.util, runpy, sys
sys.path[:0] = {paths!r}
assert importlib.util.find_spec("services") is None and importlib.util.find_spec("sim_worker") is None, "feudalnav is importable"
import numpy, zenoh
sys.argv = [{script!r}, *{args!r}]
runpy.run_path({script!r}, run_name="__main__")
"""


class DepthWalkerAgent:
    """The example's policy as an in-process Agent."""

    capabilities = Capabilities(observes=True)

    def __init__(self, **options: Any) -> None:
        self.policy = DepthWalker(**options)

    def reset(self, goal: Observation, *, seed: int) -> None:
        self.policy.reset(seed)

    def act(self, observation: Observation) -> Action:
        return Action(self.policy.act(observation.depth))


SPEC = AgentSpec("depth_walker", "harness:DepthWalkerAgent", False, "the example's policy, in process", OPTIONS)


def isolated_argv(*args: str) -> list[str]:
    """The command that runs server.py with `args` where only numpy and zenoh can be imported."""
    import numpy
    import zenoh

    paths = sorted({str(Path(m.__file__).resolve().parent.parent) for m in (numpy, zenoh)})
    return [sys.executable, "-I", "-S", "-c", LAUNCHER.format(paths=paths, script=str(SERVER), args=list(args))]
