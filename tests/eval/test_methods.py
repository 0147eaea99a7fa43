"""The method registry: stable names, what each needs, and a clear refusal when a checkpoint is missing."""

from pathlib import Path

import pytest

from flowkit.errors import ConfigError
from flowkit.eval.config import EvalSuiteConfig, read_methods_file
from flowkit.eval.methods import (
    PLANNED_METHODS,
    Method,
    MissingCheckpointError,
    available_methods,
    get_method,
    register_method,
)


def test_the_paper_methods_are_registered_with_what_they_need():
    for name in ("surgflow", "oracle", "random", "max_flow", "object_flow", "surgflow_no_aug"):
        assert name in available_methods()
    assert get_method("oracle").policy == "oracle" and get_method("oracle").checkpoint is None
    assert (get_method("surgflow").policy, get_method("surgflow").grasp_rule) == ("model", "surgflow")
    assert get_method("random").policy is None and get_method("random").checkpoint is None
    assert get_method("max_flow").checkpoint == "surgflow"  # FlowBot3D's rule on SurgFlow's predicted flow
    of = get_method("object_flow")
    assert (of.checkpoint, of.grasp_rule) == ("object_flow", "max_flow") and not of.applies_to("needle_handover")


def test_a_method_without_its_checkpoint_is_refused_with_how_to_train_it():
    with pytest.raises(MissingCheckpointError) as e:
        get_method("object_flow").checkpoint_path({"surgflow": Path("runs/sf")})
    msg = str(e.value)
    assert msg.startswith("not run: needs a checkpoint")
    assert "--checkpoint object_flow=runs/NAME" in msg and "contact_weight: 0.0" in msg
    assert get_method("surgflow").checkpoint_path({"surgflow": Path("runs/sf")}) == Path("runs/sf")
    assert get_method("oracle").checkpoint_path({}) is None


def test_registering_a_name_twice_or_a_method_that_does_nothing_raises():
    with pytest.raises(ConfigError, match="already registered"):
        register_method(Method(name="oracle", label="again", policy="oracle"))
    with pytest.raises(ConfigError, match="policy, a grasp_rule or both"):
        Method(name="nothing", label="Nothing")
    with pytest.raises(ConfigError, match="train_hint"):
        Method(name="needs", label="Needs", policy="model", checkpoint="x")


def test_unknown_and_planned_methods_are_named_in_the_error():
    with pytest.raises(ConfigError, match="unknown method 'dp4'"):
        get_method("dp4")
    assert not PLANNED_METHODS  # every row of the paper is registered (tool_flow last: flowkit.deploy.tool_flow_policy)
    assert get_method("tool_flow").policy == "tool_flow" and get_method("tool_flow").checkpoint == "tool_flow"
    with pytest.raises(ConfigError, match="unknown method"):
        EvalSuiteConfig(out=Path("o"), methods=("surgflw",))


def test_methods_file_paths_are_relative_to_the_file(tmp_path):
    f = tmp_path / "methods.yaml"
    f.write_text("checkpoints:\n  surgflow: runs/sf\n  object_flow: /abs/of\n")
    assert read_methods_file(f) == {"surgflow": tmp_path / "runs/sf", "object_flow": Path("/abs/of")}
    f.write_text("checkpoints: [a, b]\n")
    with pytest.raises(ConfigError, match="methods.yaml: checkpoints"):
        read_methods_file(f)


def test_suite_defaults_per_robot():
    c = EvalSuiteConfig(out=Path("o"), robot="lapsurgie")
    assert c.task_list == ("single_reveal", "bimanual_reveal") and c.viewpoint_list == ("similar", "extreme")
    d = EvalSuiteConfig(out=Path("o"), trials=3, decision_seeds=2, seed=10)
    assert len(d.task_list) == 4 and d.trial_seeds == [10, 11, 12] and d.grasp_seeds == [10, 11]
    with pytest.raises(ConfigError, match="viewpoints"):
        EvalSuiteConfig(out=Path("o"), viewpoints=("top",))
