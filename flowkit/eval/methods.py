"""The methods ``flowkit eval`` compares, by stable name (the paper's Tables I-III rows).

A :class:`Method` says what it needs and how it acts:

- ``policy``: a policy registered with :func:`flowkit.deploy.policy.register_policy`, run closed loop for task
  success (Tables I and III), or None;
- ``grasp_rule``: a grasp-selection rule of :data:`flowkit.eval.grasp.GRASP_RULES` applied at decision states
  (Table II): one of :func:`flowkit.train.metrics.select_grasp_points` on a contact-flow prediction, or
  ``tool_flow`` on a Tool Flow prediction (:func:`flowkit.eval.grasp.tool_flow_selection`); or None;
- ``checkpoint``: the name of the checkpoint it needs (``--checkpoint NAME=PATH`` or a methods file); both its
  policy and its grasp rule read that checkpoint's prediction. None: no learned model (oracle, random).

Adding a baseline (DP3, Tool Flow, SurgFlow+IDM, ...) is a policy registered with ``register_policy`` and/or a grasp
rule, plus one ``register_method(Method(...))`` call; :data:`PLANNED_METHODS` lists the paper's rows that are not
implemented yet, and the report shows them as such.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from flowkit.errors import ConfigError
from flowkit.eval.grasp import GRASP_RULES


class MissingCheckpointError(ConfigError):
    """A method was asked for whose checkpoint was not given."""


@dataclass(frozen=True, kw_only=True)
class Method:
    """One compared method: a stable name, what it needs and how it acts (module docstring)."""

    name: str
    """Stable key written into ``trials.jsonl`` and the report."""
    label: str
    """Row label in the report (the paper's name)."""
    policy: str | None = None
    """Registered deploy policy for task success, or None (no closed-loop rows)."""
    grasp_rule: str | None = None
    """Grasp rule for grasp-point accuracy (:data:`~flowkit.eval.grasp.GRASP_RULES`: ``surgflow``, ``random``,
    ``max_flow``, ``tool_flow``), or None."""
    checkpoint: str | None = None
    """Name of the checkpoint it needs (``--checkpoint NAME=PATH``), or None."""
    train_hint: str = ""
    """How to train that checkpoint (shown when it is missing)."""
    tasks: frozenset[str] | None = None
    """Tasks it applies to (None: all); other tasks are reported as inapplicable (the paper's '---')."""
    description: str = ""

    def __post_init__(self) -> None:
        if not self.name or not self.name.replace("_", "").isalnum():
            raise ConfigError(f"Method.name = {self.name!r}; use letters, digits and '_'")
        if self.policy is None and self.grasp_rule is None:
            raise ConfigError(f"Method {self.name!r}: give a policy, a grasp_rule or both")
        if self.grasp_rule is not None and self.grasp_rule not in GRASP_RULES:
            raise ConfigError(f"Method {self.name!r}: grasp_rule = {self.grasp_rule!r}; use one of {list(GRASP_RULES)}")
        if self.checkpoint is not None and not self.train_hint:
            raise ConfigError(f"Method {self.name!r} needs checkpoint {self.checkpoint!r}: give train_hint "
                              "(how to train it)")

    def applies_to(self, task: str) -> bool:
        """Whether the method is defined on ``task``."""
        return self.tasks is None or task in self.tasks

    def checkpoint_path(self, checkpoints: Mapping[str, Path]) -> Path | None:
        """The path of the checkpoint it needs from ``checkpoints`` (name -> path), None when it needs none.

        Raises :class:`MissingCheckpointError` naming the option and how to train it when it is not given."""
        if self.checkpoint is None:
            return None
        if self.checkpoint not in checkpoints:
            raise MissingCheckpointError(self.missing_reason())
        return Path(checkpoints[self.checkpoint])

    def missing_reason(self) -> str:
        """The 'not run' line of a method whose checkpoint is missing."""
        return (f"not run: needs a checkpoint ({self.name!r} reads checkpoint {self.checkpoint!r}; pass "
                f"--checkpoint {self.checkpoint}=runs/NAME; {self.train_hint})")


_METHODS: dict[str, Method] = {}


def register_method(method: Method) -> Method:
    """Register ``method`` under ``method.name``; a name registered twice raises :class:`ConfigError`."""
    if method.name in _METHODS:
        raise ConfigError(f"method {method.name!r} is already registered")
    if method.name in PLANNED_METHODS:
        PLANNED_METHODS.pop(method.name)
    _METHODS[method.name] = method
    return method


def available_methods() -> list[str]:
    """Registered method names, in registration order (the report's row order)."""
    return list(_METHODS)


def get_method(name: str) -> Method:
    """The registered method ``name``; an unknown name raises :class:`ConfigError` listing the known ones."""
    try:
        return _METHODS[name]
    except KeyError:
        planned = f" ({name!r} is planned: {PLANNED_METHODS[name]})" if name in PLANNED_METHODS else ""
        raise ConfigError(f"unknown method {name!r}{planned}; choose from {available_methods()}") from None


#: The paper's rows that flowkit does not implement yet: name -> what it is (issue 15). Shown in the report.
PLANNED_METHODS: dict[str, str] = {}

_TRAIN = "train it with `flowkit train DATASET --out runs/NAME`"

register_method(Method(
    name="oracle", label="Oracle (true contact flow)", policy="oracle",
    description="The true future contact flow of the seed's scripted demonstration: the upper rung of the ladder "
                "(perception, controller and execution alone)."))
register_method(Method(
    name="surgflow", label="SurgFlow", policy="model", grasp_rule="surgflow", checkpoint="surgflow",
    train_hint=_TRAIN,
    description="The contact-flow generator with the contact-weighted optimiser; grasp point: the query of highest "
                "predicted contact."))
register_method(Method(
    name="random", label="Random", grasp_rule="random",
    description="A uniformly random object query (two for bimanual_reveal)."))
register_method(Method(
    name="max_flow", label="Max Flow", grasp_rule="max_flow", checkpoint="surgflow", train_hint=_TRAIN,
    description="FlowBot3D's rule on SurgFlow's predicted flow: the mean of the top-k queries by |flow| at step H "
                "(two clusters for bimanual_reveal)."))
register_method(Method(
    name="object_flow", label="Object Flow (w/o contact)", policy="object_flow", grasp_rule="max_flow",
    checkpoint="object_flow",
    train_hint="train a generator without contact: a training YAML with `loss: {contact_weight: 0.0}`, "
               "`flowkit train DATASET --config object_flow.yaml --out runs/object_flow`",
    tasks=frozenset({"single_reveal", "bimanual_reveal", "needle_pickup"}),
    description="A generator trained without contact: grasp where the predicted flow is largest (Max Flow's rule "
                "on its own flow), the same optimiser; no release criterion, so needle_handover is inapplicable."))
register_method(Method(
    name="dp3", label="DP3", policy="dp3", checkpoint="dp3",
    train_hint="train it on the same demonstrations' recorded kinematics: `flowkit train DATASET --config dp3_cpu "
               "--out runs/dp3` (a `flowkit sim dataset`, which writes observation.state and action)",
    description="3D Diffusion Policy (Ze et al. 2024): a compact point-cloud encoder and the arms' state condition "
                "a DDIM-sampled chunk of tip poses and jaw angles (flowkit.model.dp3); no contact flow, no "
                "optimiser; no grasp-point rule (Table II)."))
register_method(Method(
    name="surgflow_idm", label="SurgFlow+IDM", policy="surgflow_idm", checkpoint="surgflow_idm",
    train_hint="train an inverse dynamics model on the same demonstrations' recorded actions, paired with the "
               "SurgFlow generator: `flowkit train DATASET --config idm_cpu --generator runs/surgflow --out "
               "runs/idm` (a `flowkit sim dataset`, which writes observation.state and action)",
    description="SurgFlow's predicted object flow and contact with an inverse dynamics model in place of the "
                "contact-weighted optimiser (flowkit.model.idm): the IDM run records the generator it pairs with; "
                "no grasp-point rule (Table II)."))
register_method(Method(
    name="tool_flow", label="Tool Flow", policy="tool_flow", grasp_rule="tool_flow", checkpoint="tool_flow",
    train_hint="train the generator on the tools' motion: `flowkit train DATASET --config tool_flow_cpu --out "
               "runs/tool_flow` (any flowkit dataset: its observation.tool{i}.jaw_midpoint columns are the queries)",
    description="ToolFlowNet's formulation (Seita et al. 2023): the generator, trained on the tools' jaw midpoints, "
                "predicts each tool's motion and closure; decoded as a rigid motion (the midpoint's translation, the "
                "grasp orientation from the object's geometry as SurgFlow's); the jaws close within 3 mm of the "
                "cloud point nearest the predicted closing position and open when the predicted closure falls "
                "(flowkit.deploy.tool_flow_policy). Grasp point (Table II): its generator on the jaw midpoints at the "
                "decision frame; the object query nearest the grasping arm's predicted position at its first "
                "predicted closing step, or at its closest approach when no closing is predicted within H (both "
                "arms for bimanual_reveal; flowkit.eval.grasp.tool_flow_selection)."))
register_method(Method(
    name="surgflow_no_aug", label="SurgFlow w/o aug.", policy="model", grasp_rule="surgflow",
    checkpoint="surgflow_no_aug",
    train_hint="train it without occlusion augmentation: a training YAML with `augment: {mask_prob: 0.0}`, "
               "`flowkit train DATASET --config no_aug.yaml --out runs/no_aug`",
    description="SurgFlow trained without occlusion augmentation (Table III's ablation)."))
