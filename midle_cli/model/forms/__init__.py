"""The forms of f_phi: one record per form, in one registry.

A form is a way f_phi reads the history into theta_t. Its record says what the rest of the
code needs to know of it, so that nothing outside this registry compares a form's name:

- ``recurrent``: theta_t carries over from theta_0, so each episode may start from a start of its
  own (``fit.start = "episode"``) and the robot can filter the person's commands through it;
- ``confidence``: it can carry a confidence head (the human's rationality beta_hat_t);
- ``filterable``: with theta in box bounds, the robot's command filter can run through it;
- ``reads_task``: its computation reads the task's constants (its prediction or its evidence), so
  reading a model rebuilds the recorded task and a fine-tune follows its demos' task;
- ``build(cfg, task)``: a fresh model (``task`` may be None where the form does not read it);
  ``check(task, demos, source, name)``: refuse demos it cannot fit;
- ``starts_still``: an untrained model holds theta_0 (its last layer or its gain starts at zero), so no
  change is learnt by chance; a form whose prior is a step along the error's gradient starts moving;
- ``unused_weights``: prefixes of weights that models of this form stored before they were left out
  (read and ignored, so older models load);
- ``contains``: the learner families (``midle_cli.learners.FAMILIES``) whose update is the form's
  at some value of its weights and start, so a fit can recover that learner exactly;
  ``approaches``: those it reaches only in a limit of its weights; ``general``: it has an unstructured
  learned part (attention over the history, an MLP update or residual) that may approximate any
  other rule, without containing it. ``holds(family)`` says which, for the claims tables.

Adding a form is one module and one record here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from midle_cli.errors import one_of
from midle_cli.model.forms.adaptive import AdaptiveForm
from midle_cli.model.forms.bayes_step import BayesStepForm, check_evidence_frame
from midle_cli.model.forms.gradient import GradientForm, GradientStepForm, check_goal_frame
from midle_cli.model.forms.rule import RecurrentForm, RuleForm
from midle_cli.model.forms.transformer import TransformerForm
from midle_cli.model.fphi import FPhiBase, ModelConfig
from midle_cli.model.sequences import Sequences
from midle_cli.tasks import Task

Check = Callable[[Task, Sequences, str, str], None]
"""Refuse demos (a task and its padded steps, named by a source label) that a form cannot fit: (task, seq, source, form name)."""


def _no_check(task: Task, seq: Sequences, source: str, form: str) -> None:
    """Every task's demos suit the form."""


def _needed(task: Task | None, form: str) -> Task:
    if task is None:
        raise ValueError(f"the {form} form of f_phi reads the task's constants; none was given")
    return task


@dataclass(frozen=True)
class Form:
    """One form of f_phi and what the rest of the code needs to know of it (module docstring)."""

    name: str
    build: Callable[[ModelConfig, Task | None], FPhiBase]
    doc: str
    recurrent: bool = False
    confidence: bool = True
    filterable: bool = False
    reads_task: bool = False
    check: Check = _no_check
    starts_still: bool = True
    unused_weights: tuple[str, ...] = ()
    contains: tuple[str, ...] = ()
    approaches: tuple[str, ...] = ()
    general: bool = False

    def holds(self, family: str) -> str:
        """Whether the form's family holds a learner family's rule: "yes", "in a limit", "general" (only approximately) or "no"."""
        if family in self.contains:
            return "yes"
        if family in self.approaches:
            return "in a limit"
        return "general" if self.general else "no"

    def filters(self, cfg: ModelConfig) -> bool:
        """Whether the robot's command filter runs through a model of this form and config (box bounds, no confidence head).

        A confidence head scores commands at its own beta^_t, which the filter's measurement does not model.
        """
        return self.filterable and not cfg.simplex and cfg.confidence <= 0


FORMS: dict[str, Form] = {form.name: form for form in (
    Form("transformer", lambda cfg, task: TransformerForm(cfg),
         "the paper's: theta_t read from the whole history by causal attention", general=True),
    Form("rule", lambda cfg, task: RuleForm(cfg),
         "a learned update theta_{t+1} = theta_t + g(step_t, theta_t)", recurrent=True, filterable=True, general=True),
    Form("gradient", lambda cfg, task: GradientForm(cfg, _needed(task, "gradient")),
         "the rule, with g also reading the gradient of the human's prediction error at theta_t",
         recurrent=True, filterable=True, reads_task=True, check=check_goal_frame,
         contains=("prediction-error",), general=True),  # its MLP at zero is gradient-step
    Form("gradient-step", lambda cfg, task: GradientStepForm(cfg, _needed(task, "gradient-step")),
         "that gradient alone times a learned per-entry step: a gradient learner whose step and start are fitted",
         recurrent=True, filterable=True, reads_task=True, check=check_goal_frame, unused_weights=("rule.",),
         contains=("prediction-error",)),
    Form("bayes-step", lambda cfg, task: BayesStepForm(cfg, _needed(task, "bayes-step")),
         "a goal belief over the task's finite theta set moved by a fitted multiple of each theta's command likelihood",
         recurrent=True, confidence=False, reads_task=True, check=check_evidence_frame, unused_weights=("rule.",),
         contains=("bayes",)),
    Form("adaptive", lambda cfg, task: AdaptiveForm(cfg, _needed(task, "adaptive")),
         "that gradient through a positive rate that changes with experience, saturates and forgets towards theta_0, plus a "
         "residual MLP shrunk towards zero", recurrent=True, confidence=False, filterable=True, reads_task=True, check=check_goal_frame,
         starts_still=False, approaches=("prediction-error", "forgetting", "sign"), general=True),  # saturation s -> inf or 0
)}
"""Every form of f_phi by name (``fit.arch``)."""


AUTO = "auto"
"""The fit.arch value that names no form: the fit chooses one among ``fit.candidates`` (model/selection.py)."""


def chooses(arch: str) -> bool:
    """Whether fit.arch = ``arch`` leaves the form to the choice among fit.candidates by held-out score."""
    return arch == AUTO


def fit_form(arch: str) -> Form | None:
    """The form fit.arch names, None for ``auto``; an unknown name is a UsageError listing auto and the forms."""
    if chooses(arch):
        return None
    one_of("fit.arch", arch, (AUTO, *FORMS), "--set fit.arch=transformer")
    return FORMS[arch]


def form_of(name: str) -> Form:
    """The form called ``name``; an unknown name is a UsageError listing the forms."""
    one_of("fit.arch", name, tuple(FORMS), "--set fit.arch=transformer")
    return FORMS[name]


def build_model(cfg: ModelConfig, task: Task | None = None) -> FPhiBase:
    """A fresh f_phi of the form ``cfg.arch`` on ``task`` (needed where the form reads it)."""
    return form_of(cfg.arch).build(cfg, task)


__all__ = ["AUTO", "FORMS", "Form", "RecurrentForm", "build_model", "chooses", "fit_form", "form_of"]
