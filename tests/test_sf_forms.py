"""SF-RL's two forms: the learning form (AgentConfig's defaults) and the paper's text
(agent=sf_rl_paper, config.SF_RL_PAPER), their config files and their Table 1 method names."""

import dataclasses
import json
import os

import pytest
import yaml

from sfjax import report
from sfjax.agent.config import SF_RL_PAPER, AgentConfig, NetworkConfig, RunConfig, TaskConfig, is_sf_rl_paper, validate

CONFIGS = os.path.join(os.path.dirname(__file__), "..", "configs", "agent")


def _agent_yaml(name):
    with open(os.path.join(CONFIGS, name + ".yaml"), encoding="utf-8") as f:
        return yaml.safe_load(f)


@pytest.mark.parametrize("name,transfer", [("sf_rl_paper", "none"), ("sf_rl_transfer_paper", "sf_transfer")])
def test_paper_agent_files_set_the_paper_form(name, transfer):
    cfg = _agent_yaml(name)
    assert cfg["kind"] == "sf_rl" and cfg["transfer"] == transfer
    assert {k: cfg[k] for k in SF_RL_PAPER} == SF_RL_PAPER
    assert is_sf_rl_paper(cfg) and is_sf_rl_paper(AgentConfig(**SF_RL_PAPER))


@pytest.mark.parametrize("name", ["sf_rl", "sf_rl_transfer"])
def test_default_agent_files_are_the_learning_form(name):
    cfg = _agent_yaml(name)
    assert not set(SF_RL_PAPER) & set(cfg)  # the dataclass defaults
    agent = AgentConfig(**cfg)
    assert not is_sf_rl_paper(agent)
    assert (agent.sf_target, agent.phi_norm, agent.sf_q_weight) == ("full", "l2", 10.0)
    # the protocol's reading of the paper, every method: 5,000 env steps between target copies at
    # one update per 4 of them; old tasks tested by Eq. 9 (the paper's form file sets Eq. 8)
    assert (agent.target_update_every, agent.old_task_eq) == (1250, 9)
    assert _agent_yaml("sf_rl_transfer_paper")["old_task_eq"] == 8


def test_method_names_tell_the_forms_apart():
    learn, paper = AgentConfig(), AgentConfig(**SF_RL_PAPER)
    d = dataclasses.asdict
    assert report.method_name("sf_rl", "none", d(learn)) == "sf_rl"
    assert report.method_name("sf_rl", "sf_transfer", d(learn)) == "sf_rl_transfer"
    assert report.method_name("sf_rl", "none", d(paper)) == "sf_rl_paper"
    assert report.method_name("sf_rl", "sf_transfer", d(paper)) == "sf_rl_transfer_paper"
    assert report.method_name("dqn", "none", d(paper)) == "dqn"  # not an SF-RL agent
    # one of the four keys off the paper's value is not the paper's form
    assert not is_sf_rl_paper(dataclasses.replace(paper, sf_q_weight=1.0))
    assert {"sf_rl_paper", "sf_rl_transfer_paper"} <= set(report.METHODS)


def test_a_run_from_before_the_learning_form_reports_as_the_paper_form(tmp_path):
    """A run whose config lacks the four keys was the paper's form: its rows are relabelled."""
    agent = {"kind": "sf_rl", "transfer": "sf_transfer", "lr": 2.5e-5}
    (tmp_path / "config.yaml").write_text(yaml.safe_dump({"agent": agent, "method": "sf_rl_transfer"}))
    row = {"event": "final_test", "method": "sf_rl_transfer", "test_map": "map1"}
    (tmp_path / "metrics.jsonl").write_text(json.dumps(row) + "\n")
    cfg, rows = report.load_run(tmp_path)
    assert cfg["method"] == "sf_rl_transfer_paper" and rows[0]["method"] == "sf_rl_transfer_paper"
    assert report.stage_method(cfg, 0) == "sf_rl_paper"
    agent.update(sf_target="full")  # a learning-form run keeps its name
    (tmp_path / "config.yaml").write_text(yaml.safe_dump({"agent": agent, "method": "sf_rl_transfer"}))
    assert report.load_run(tmp_path)[0]["method"] == "sf_rl_transfer"


@pytest.mark.parametrize(
    "over,msg",
    [
        (dict(sf_target="both"), "agent.sf_target='both' is not one of psi, full"),
        (dict(phi_norm="l1"), "agent.phi_norm='l1' is not one of none, l2"),
        (dict(sf_target="psi", sf_q_weight=0.0, fused_update=False, old_head_data="own"), None),
        (dict(fused_update=False), "agent.sf_q_weight=10.0 is a term of SF-RL's fused update"),
    ],
)
def test_the_form_s_keys_are_validated(over, msg):
    agent = dataclasses.replace(AgentConfig(), **over)
    args = (agent, NetworkConfig(), RunConfig(), TaskConfig())
    if msg is None:
        validate(*args)
        return
    with pytest.raises(ValueError, match=msg.replace("(", r"\(").replace(".", r"\.")):
        validate(*args)


def test_dqn_ignores_the_sf_form_keys():
    # SF-RL refuses the Q loss without the fused update (above); DQN has neither
    validate(AgentConfig(kind="dqn", fused_update=False), NetworkConfig(), RunConfig(), TaskConfig())
