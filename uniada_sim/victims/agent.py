"""The project's own trained agents as victims: ``agent:NAME`` (``agents/<NAME>``) or ``agent:FOLDER``."""
from __future__ import annotations

from uniada_sim.policies.agents import AgentError, load_agent
from uniada_sim.sim.units import scenario_units
from uniada_sim.victims.spec import Victim, VictimError


def load(spec: str, kind: str, rest: str, device: str = "cpu") -> Victim:
    try:
        agent = load_agent(rest, device=device)
    except AgentError as err:
        raise VictimError(str(err)) from None
    units = scenario_units(agent.config["scenario"])
    return Victim(agent.model, units, agent.name, agent.name, f"agent:{agent.folder.resolve()}", agent.weights_sha256,
                  frame_shape=agent.frame_shape, scenario=agent.config["scenario"], config=agent.config,
                  folder=agent.folder)
