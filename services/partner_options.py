"""The simulated human partner's parameters (sim_worker.evaluation.simulated_human.SimulatedHuman), as data: what a
job with hf_mode "simulated" may set in its `partner` field, and the benches' `--partner KEY=VALUE`.

The api checks a job's `partner` against these at submission (422 naming the parameter and what it accepts) and the
sim worker builds the partner with them; this room imports no pybullet, so the specs are written here by hand and a
test checks that they agree with SimulatedHuman's fields (tests/test_simulated_human.py).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from services.agent_options import OptionError, OptionSpec
from services.states import HfMode

PARTNER_OPTIONS: tuple[OptionSpec, ...] = (
    OptionSpec("check_every", int, 40, "steps between the partner's looks at the agent's progress", minimum=1,
               maximum=100_000),
    OptionSpec("progress_m", float, 0.5, "geodesic progress since the last look (m) that leaves the agent alone",
               minimum=0.0),
    OptionSpec("away_margin_m", float, 1.0, "a look's 'away' from the agent's node only where that node is this much "
               "farther from the goal than the best one (m)", minimum=0.0),
    OptionSpec("here_m", float, 1.5, "within this of the goal (m) the agent is there: 'toward' its own node",
               minimum=0.0),
    OptionSpec("max_interventions", int, 8, "clicks per episode at most", minimum=0, maximum=1000),
    OptionSpec("not_here", bool, True, "'away' on the agent's node where its goal confidence is high far from the goal"),
    OptionSpec("not_here_confidence", float, 0.9, "the goal confidence from which the partner says 'not here'",
               minimum=0.0, maximum=1.0),
    OptionSpec("not_here_m", float, 1.5, "'not here' only where the agent is farther than this from the goal (m)",
               minimum=0.0),
    OptionSpec("not_here_spacing_m", float, 1.0, "no second 'not here' within this of an earlier one (m)", minimum=0.0),
)
PARTNER_SPECS: dict[str, OptionSpec] = {spec.name: spec for spec in PARTNER_OPTIONS}
PARTNER_DEFAULTS: dict[str, Any] = {spec.name: spec.default for spec in PARTNER_OPTIONS}


def check_partner(partner: Mapping[str, Any]) -> None:
    """Raise OptionError (field "partner") naming every parameter of `partner` the simulated partner does not take,
    or takes other values for."""
    problems: dict[str, str] = {}
    for name, value in partner.items():
        spec = PARTNER_SPECS.get(name)
        if spec is None:
            problems[name] = f"the simulated partner has no parameter {name!r}; its parameters are: {', '.join(PARTNER_SPECS)}"
        elif (why := spec.problem(value)) is not None:
            problems[name] = why
    if problems:
        raise OptionError("the simulated partner", problems, field="partner")


def partner_mode_problem(partner: Mapping[str, Any], hf_mode: str) -> str | None:
    """Why a job's or an evaluation's partner parameters cannot go with its hf_mode (only the simulated partner
    takes them); None where they can. The api and `feudalnav eval` each raise it as their own error."""
    if partner and str(hf_mode) != HfMode.SIMULATED:
        return f"the simulated partner's parameters need hf_mode {HfMode.SIMULATED.value!r}, got {str(hf_mode)!r}"
    return None
