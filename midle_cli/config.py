"""Each stage's config class (a frozen dataclass of its settings, with their checks) and the typed ``resolve_stage``.

How values are layered and coerced is the settings engine's (settings.py); the settings
themselves, their defaults and their valid ranges are here.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from typing import Any

from midle_cli.artifacts.task_record import TaskRecord
from midle_cli.corrections import DEMO_ROBOTS, check_demo_robot
from midle_cli.errors import UsageError, one_of, require
from midle_cli.identity import counts, never
from midle_cli.model import FORMS, SHARED, START_FORMS, Form, chooses, fit_form, form_of
from midle_cli.model.selection import CANDIDATES
from midle_cli.physics import check_physics
from midle_cli.planning import PlannerSettings
from midle_cli.settings import C, Layers, Resolved, resolve_layers
from midle_cli.tasks import DEFAULT_TASK, task_class
from midle_cli.teaching.baselines import BASELINES, RANDOM_STREAM_OFFSET, TRAINED_BASELINES
from midle_cli.teaching.human import FILTER, check_belief, filters
from midle_cli.teaching.oracle_choice import MAX_ORACLE_SEEDS, ORACLE_SEED_STRIDE
from midle_cli.teaching.people import DEMOS, HIGHEST_OFFSET, PEOPLE, PRIOR, SEPARATE, SHARED_STREAMS, STREAMS
from midle_cli.teaching.robot_kinds import planner_kind

MAX_SEED = 2**63 - 1
"""Largest seed: the random generators take 64-bit seeds and the demos store the seed as int64."""
MAX_ENSEMBLE = 64  # members of one model: each is a whole fit, so more is a mistake rather than a plan

TRAINING_BYTES_PER_WEIGHT = 16  # float32 weight, its gradient and Adam's two moments: a floor, activations come on top


def default_text(key: str) -> str:
    """The default of setting ``key`` (``fit.epochs``, ``teach.mpc.horizon``) as help and fix hints spell it."""
    section, *path = key.split(".")
    value: Any = STAGE_CONFIGS[section]()
    for name in path:
        if not dataclasses.is_dataclass(value) or name not in {f.name for f in dataclasses.fields(value)}:
            raise KeyError(f"no setting {key}")
        value = getattr(value, name)
    if isinstance(value, (tuple, list)):
        return ",".join(str(v) for v in value)
    return str(value).lower() if isinstance(value, bool) else str(value)


def set_default(key: str) -> str:
    """The fix hint that puts setting ``key`` back to its default: ``--set KEY=DEFAULT``."""
    return f"--set {key}={default_text(key)}"


def check_seed(key: str, seed: int, highest: int, why: str = "") -> None:
    """A usage error unless ``seed`` is in 0..highest (the range the stage's generators take); ``why`` explains the range."""
    require(0 <= seed <= highest, key, f"in 0..{highest}{f' ({why})' if why else ''}", seed, "--seed 0")


def _a_study(cfg: SimulateConfig) -> bool:
    """Whether simulate runs a user study (it has conditions), whose settings then count: demos keep the ids of before."""
    return bool(cfg.conditions)


@dataclass(frozen=True)
class SimulateConfig:
    """Settings of `midle simulate`."""

    task: str = DEFAULT_TASK
    """Task to simulate (lunar-lander, robot-arm, goal-influence, preference-influence)."""
    episodes: int = 50
    """Number of demonstrations (the paper uses 50)."""
    seed: int = 0
    """Seed of every random draw."""
    alpha: float = 0.5
    """Shared-control weight of the robot, u = alpha uR + (1 - alpha) uH (paper: 0.5)."""
    physics: str = "linear"
    """True physics: linear (the task's own model) or mujoco (the 7-DOF arm; robot-arm only)."""
    robot: str = "structured"
    """The demos' robot: structured (the task's correction basis, held or ramped, plus noise), noise (white noise) or
    switching (docs/commands/simulate.md)."""
    conditions: tuple[str, ...] = field(default=(), metadata=counts(_a_study))
    """A simulated user study's conditions, e.g. active-teaching/bias-x, no-teaching/bias-y (empty: demos, not a study)."""
    participants: int = field(default=10, metadata=counts(_a_study))
    """User study: simulated participants, each taking every condition (paper: 10 took the study)."""
    trials: int = field(default=3, metadata=counts(_a_study))
    """User study: consecutive episodes per participant and condition (paper: 3 demos per condition)."""

    def validate(self) -> None:
        """Raise a UsageError naming the first invalid value and its valid range."""
        check_demo_robot(self.robot)
        if self.participants < 1 or self.trials < 1:
            raise UsageError(f"simulate.participants and simulate.trials must be >= 1, got {self.participants} and {self.trials}; "
                             f"fix: --participants {default_text('simulate.participants')} --trials {default_text('simulate.trials')}")
        require(self.episodes >= 1, "simulate.episodes", ">= 1", self.episodes,
                f"--episodes {default_text('simulate.episodes')}")
        check_seed("simulate.seed", self.seed, MAX_SEED, "the random generator's range; -1 marks ingested demos")
        require(0.0 <= self.alpha <= 1.0, "simulate.alpha", "in [0, 1]", self.alpha,
                f"--alpha {default_text('simulate.alpha')}")
        check_physics(self.task, self.physics)


INGEST_FORMATS = ("auto", "csv", "jsonl", "lerobot", "hdf5", "rosbag", "mcap")


@dataclass(frozen=True)
class IngestConfig:
    """Settings of `midle ingest` (the mapping file's content is recorded beside them)."""

    task: str | None = None
    """Task the logs demonstrate (sets the state size n, command size m and the theta layout); required."""
    format: str = "auto"
    """Input format: auto (from the paths), csv, jsonl, lerobot, hdf5, rosbag or mcap."""
    mapping: str | None = None
    """Mapping file (TOML) naming the source's fields; None: the format's defaults."""
    fps: float | None = None
    """Rate of the output grid (frames/s); None: 1/task.dt when task.dt is set, else the source's rate."""
    participant: str = ""
    """Participant id of episodes whose source names none."""
    condition: str = ""
    """Study condition of episodes whose source names none."""
    alpha: float = 0.5
    """Shared-control weight used to derive u = alpha uR + (1 - alpha) uH, or uR, when the source lacks it."""
    max_gap: float | None = None
    """Longest gap (s) between valid samples inside an episode; None: 5 grid steps."""
    on_gap: str = "split"
    """A longer gap splits the episode in two (split) or drops the whole episode (reject)."""
    time_order: str = "drop"
    """Rows whose time goes backwards are dropped (drop) or the rows are sorted by time (sort)."""
    out_of_range: str = "drop"
    """Values outside the mapping's [limits] are dropped and filled from neighbours (drop) or clipped (clip)."""
    min_frames: int = 2
    """Shortest episode kept, in frames; shorter pieces are quarantined."""
    assets: str | None = None
    """Folder of the mesh files named in an HDF5 demo's model_file; None: replay without mesh geometry."""
    max_rows: int = field(default=10_000_000, metadata=counts(never))
    """Most source rows one run reads (data rows, lines, HDF5 steps, messages), counted before parsing; more is refused (exit 3)."""
    episodes: str | None = field(default=None, metadata=counts(lambda c: c.episodes is not None))
    """Source episodes to keep, by position in reading order from 0: "0:20", "3", "0:10,40:50"; None: all."""

    def validate(self) -> None:
        """Raise a UsageError naming the first invalid value and its valid choices."""
        choices = {"format": INGEST_FORMATS, "on_gap": ("split", "reject"), "time_order": ("drop", "sort"),
                   "out_of_range": ("drop", "clip")}
        for key, valid in choices.items():
            one_of(f"ingest.{key}", getattr(self, key), valid)
        positive = {"fps": self.fps, "max_gap": self.max_gap}
        for key, value in positive.items():
            require(value is None or value > 0, f"ingest.{key}", "> 0", value, f"--set ingest.{key}=<positive number>")
        require(0.0 <= self.alpha <= 1.0, "ingest.alpha", "in [0, 1]", self.alpha, set_default("ingest.alpha"))
        require(self.min_frames >= 1, "ingest.min_frames", ">= 1", self.min_frames)
        require(self.max_rows >= 1, "ingest.max_rows", ">= 1", self.max_rows, set_default("ingest.max_rows"))


@dataclass(frozen=True)
class FitConfig:
    """Settings of `midle fit` (the task and its constants come from the demos)."""

    task: str | None = None
    """Expected task of the demos; None accepts the demos' own."""
    epochs: int = 50
    """Training epochs (the paper trains 50)."""
    seed: int = 0
    """Seed of the initial weights, the train/validation split and the shuffling."""
    lr: float = 3e-3
    """Adam step size."""
    batch_size: int = 16
    """Episodes per mini-batch."""
    patience: int = 15
    """Early stopping: epochs without a better validation log-likelihood."""
    val_fraction: float = 0.2
    """Share of episodes held out for validation (at least one)."""
    device: str = "cpu"
    """cpu or cuda."""
    d_model: int = 64
    """Transformer width."""
    n_heads: int = 4
    """Attention heads."""
    n_layers: int = 2
    """Transformer blocks."""
    d_ff: int = 128
    """Feed-forward width per block."""
    encoder_hidden: int = 64
    """Width of the per-step MLP encoder (and of the rule's MLP)."""
    arch: str = "transformer"
    """f_phi's form: auto (the candidate of fit.candidates that best predicts held-out people's commands as the robot reads
    theta^, docs/forms.md), transformer (the paper's, attention over the history), rule (a learned update theta_{t+1} = theta_t +
    g(step_t, theta_t)), gradient (rule, with g also reading the gradient of the human's prediction error at theta_t) or
    gradient-step (that gradient alone times a learned per-entry step: a gradient learner whose step and start are fitted) or
    bayes-step (a belief over the task's finite theta set moved by a fitted multiple of each theta's command likelihood) or
    adaptive (that gradient through a positive rate that changes with experience, saturates and forgets towards theta_0, plus a
    residual MLP shrunk towards zero)."""
    candidates: tuple[str, ...] = field(default=CANDIDATES, metadata=counts(lambda c: c.chooses_form))
    """fit.arch=auto: the forms fitted and compared, in the order that breaks a tie (recurrent ones with a start per episode,
    the others with a shared one); a form that cannot fit the demos (or a confidence head) is left out, and says why."""
    start: str = field(default=SHARED, metadata=counts(lambda c: c.start != SHARED))
    """theta_0 of the episodes: shared (one for every episode) or episode (each training episode fits a start of its own, the
    model's start is their mean, and validation episodes are scored from starts fitted to their own commands; recurrent
    forms only: rule, gradient, gradient-step, bayes-step). Demos whose people began with different beliefs need it: with one shared start
    the fit hedges (robot arm, gradient form: theta^_0 B 0.52 / 0.56 against 0.7)."""
    episodes_where: tuple[str, ...] = ()
    """Keep only episodes whose column equals a value, e.g. ["participant=p03"] (all must hold)."""
    ood_quantile: float = 0.05
    """Episodes scoring below this quantile of the validation episodes' log-likelihood are flagged."""
    response_episodes: int = 50
    """Held-out episodes simulated with the demos' learner to score f_phi's response to another robot (0: none)."""
    response_robot: str = "auto"
    """Their robot: auto (switching; structured for switching demos), structured, noise or switching."""
    ensemble: int = field(default=1, metadata=counts(lambda c: c.ensemble != 1))
    """Members K: K > 1 fits K models, member k on a bootstrap resample of the training episodes with seed + k (1: one model)."""
    confidence: bool = field(default=False, metadata=counts(lambda c: c.confidence))
    """f_phi also predicts the human's rationality beta_hat_t per step, and the fit's likelihood uses it (false: the task's beta)."""
    confidence_floor: float = field(default=0.01, metadata=counts(lambda c: c.confidence))
    """Lowest beta_hat_t / beta the confidence head may give (keeps log beta_hat finite; the fit sets where it sits)."""

    @property
    def chooses_form(self) -> bool:
        """fit.arch = auto: the form is the candidate that scores best on held-out episodes (model/selection.py)."""
        return chooses(self.arch)

    def _check_form(self, form: Form) -> None:
        if self.confidence and not form.confidence:
            raise UsageError(f"fit.arch={self.arch} reads the human's rationality from its fitted temperature, so it takes no confidence "
                             "head; fix: --set fit.confidence=false")
        one_of("fit.start", self.start, START_FORMS, "--set fit.start=shared")
        if self.start == "episode" and not form.recurrent:
            recurrent = ", ".join(f.name for f in FORMS.values() if f.recurrent)
            raise UsageError(f"fit.start=episode needs a recurrent f_phi ({recurrent}), fit.arch is {self.arch}, whose theta_t "
                             "is read afresh from the history at every step; fix: --set fit.arch=gradient (or fit.start=shared)")

    def _check_candidates(self) -> None:
        if not self.candidates or len(set(self.candidates)) != len(self.candidates):
            raise UsageError(f"fit.candidates must name at least one form, each once, got {list(self.candidates)}; "
                             f"fix: --set fit.candidates={list(CANDIDATES)}".replace("'", '"'))
        for name in self.candidates:
            form_of(name)  # an unknown name is a usage error listing the forms
        if self.start != SHARED:
            raise UsageError(f"fit.start={self.start}: under fit.arch=auto each candidate takes its own start (recurrent forms one per "
                             "episode, the others a shared one); fix: drop fit.start, or give the form with --set fit.arch=NAME")
        if self.confidence and not any(FORMS[n].confidence for n in self.candidates):
            raise UsageError(f"fit.confidence: none of fit.candidates ({', '.join(self.candidates)}) takes a confidence head; "
                             "fix: add transformer to fit.candidates, or --set fit.confidence=false")

    def validate(self) -> None:
        """Raise a UsageError naming the first invalid value and its valid range."""
        require(0.0 < self.confidence_floor < 1.0, "fit.confidence_floor", "in (0, 1)", self.confidence_floor,
                set_default("fit.confidence_floor"))
        if self.task is not None:
            task_class(self.task)  # an unknown name is a usage error listing the tasks
        check_seed("fit.seed", self.seed, MAX_SEED)
        positive = {"epochs": self.epochs, "batch_size": self.batch_size, "patience": self.patience, "d_model": self.d_model,
                    "n_heads": self.n_heads, "n_layers": self.n_layers, "d_ff": self.d_ff, "encoder_hidden": self.encoder_hidden}
        for key, value in positive.items():
            require(value >= 1, f"fit.{key}", ">= 1", value)
        form = fit_form(self.arch)
        self._check_candidates() if form is None else self._check_form(form)
        if self.d_model % self.n_heads:
            raise UsageError(f"fit.d_model ({self.d_model}) must be a multiple of fit.n_heads ({self.n_heads})")
        require(self.lr > 0, "fit.lr", "> 0", self.lr, set_default("fit.lr"))
        require(0.0 < self.val_fraction < 1.0, "fit.val_fraction", "in (0, 1)", self.val_fraction)
        if self.response_episodes < 0 or self.response_robot not in ("auto", *DEMO_ROBOTS):
            raise UsageError(f"fit.response_episodes must be >= 0 and fit.response_robot one of auto, {', '.join(DEMO_ROBOTS)}, got "
                             f"{self.response_episodes} and '{self.response_robot}'; "
                             f"fix: --set fit.response_episodes={default_text('fit.response_episodes')}")
        require(0.0 < self.ood_quantile < 1.0, "fit.ood_quantile", "in (0, 1)", self.ood_quantile)
        require(1 <= self.ensemble <= MAX_ENSEMBLE, "fit.ensemble", f"in [1, {MAX_ENSEMBLE}] members", self.ensemble,
                "--set fit.ensemble=5")
        self._check_memory()

    def _check_memory(self) -> None:
        """Refuse, before any allocation, a transformer whose training state alone is more than this machine's memory."""
        weights = self.n_layers * (4 * self.d_model**2 + 2 * self.d_model * self.d_ff)  # attention (q, k, v, out) + feed-forward
        need = TRAINING_BYTES_PER_WEIGHT * weights
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
        if need > have:
            raise UsageError(
                f"fit.d_model = {self.d_model}, fit.d_ff = {self.d_ff}, fit.n_layers = {self.n_layers} make {weights:.3g} weights, "
                f"{need / 1e9:.3g} GB to train (weights, gradients and Adam's two moments in float32), more than this machine's "
                f"{have / 1e9:.3g} GB; fix: smaller fit.d_model, fit.d_ff or fit.n_layers (default "
                f"{default_text('fit.d_model')}, {default_text('fit.d_ff')}, {default_text('fit.n_layers')})"
            )
        require(self.device in ("cpu", "cuda"), "fit.device", "cpu or cuda", f"'{self.device}'")
        for item in self.episodes_where:
            if "=" not in item:
                raise UsageError(f"fit.episodes_where items are COLUMN=VALUE (e.g. participant=p03), got '{item}'")


NO_WARM_START = "none"
WARM_STARTS = (NO_WARM_START, "mpc")


def _trains_network(cfg: TeachConfig) -> bool:
    """Whether teach.planner trains a network (PPO), whose settings then count."""
    return planner_kind(cfg.planner).network


def _chooses_oracle(cfg: TeachConfig) -> bool:
    """Whether teach.oracle_seeds applies: the oracle baseline, trained with PPO."""
    return BASELINES[cfg.baseline].reads_truth and _trains_network(cfg)


def _chooses_among(cfg: TeachConfig) -> bool:
    """Whether the Oracle is chosen among several robots (teach.oracle_seeds > 1 applies), so their settings count."""
    return cfg.oracle_seeds != 1 and _chooses_oracle(cfg)


def _warm_started(cfg: TeachConfig) -> bool:
    """Whether a trained network starts from the teach.mpc planner's behaviour, whose settings then count."""
    return _trains_network(cfg) and cfg.warm_start != NO_WARM_START


@dataclass(frozen=True)
class TeachConfig:
    """Settings of `midle teach` (the task comes from the model artifact)."""

    baseline: str = "active-teach"
    """active-teach / learning-assist (plan with f_phi), oracle (the true learner), static-assist (theta fixed)."""
    task: str | None = None
    """Expected task of the model; None accepts the model's own."""
    timesteps: int = field(default=150_000, metadata=counts(_trains_network))
    """PPO environment steps (the authors' later code trains 150k)."""
    n_envs: int = field(default=64, metadata=counts(_trains_network))
    """Environments stepped together."""
    seed: int = 0
    """Seed of the environments and of PPO."""
    alpha: float = 0.5
    """Shared-control weight of the robot (paper: 0.5)."""
    n_steps: int = field(default=32, metadata=counts(_trains_network))
    """PPO rollout length per environment between updates."""
    batch_size: int = field(default=512, metadata=counts(_trains_network))
    """PPO mini-batch size."""
    n_epochs: int = field(default=10, metadata=counts(_trains_network))
    """PPO epochs per update."""
    learning_rate: float = field(default=3e-4, metadata=counts(_trains_network))
    """PPO Adam step size."""
    gamma: float = field(default=0.99, metadata=counts(_trains_network))
    """Discount factor."""
    ent_coef: float = field(default=0.0, metadata=counts(_trains_network))
    """Entropy bonus."""
    net_arch: tuple[int, ...] = field(default=(64, 64), metadata=counts(_trains_network))
    """Hidden layers of the policy and value networks."""
    planner: str = field(default="ppo", metadata=counts(lambda c: not _trains_network(c)))
    """ppo (train a policy network, the paper's) or mpc (plan every step at run time through the human model, teach.mpc.*)."""
    mpc: PlannerSettings = field(default=PlannerSettings(), metadata=counts(lambda c: not _trains_network(c) or _warm_started(c)
                                                                           or _chooses_among(c)))
    """The model-predictive planner's settings (teach.mpc.horizon, .iterations, .method, ...; planner mpc, PPO's warm start, or
    the Oracle's whole-episode candidate, whose horizon is the episode's)."""
    warm_start: str = field(default="none", metadata=counts(_warm_started))
    """PPO's start: none (SB3's random network) or mpc (clone the teach.mpc planner's rollouts in the MDP first)."""
    warm_start_episodes: int = field(default=128, metadata=counts(_warm_started))
    """mpc warm start: planner episodes rolled out in the MDP (whole batches of n_envs)."""
    warm_start_epochs: int = field(default=200, metadata=counts(_warm_started))
    """mpc warm start: regression epochs over the planner's steps (mini-batches of batch_size)."""
    warm_start_std: float = field(default=0.3, metadata=counts(_warm_started))
    """mpc warm start: the actor's std after cloning, in action bounds (PPO's exploration while it fine-tunes)."""
    belief: str = field(default=FILTER, metadata=counts(lambda c: not filters(c.belief) and BASELINES[c.baseline].reads_f_phi))
    """What the robot believes about the person's theta_t when it runs (active-teach, learning-assist): filter (f_phi fitted
    with fit.start=episode: each person's start is inferred from their commands by an extended Kalman filter through f_phi;
    an ensemble, a bayes-step belief, a confidence head or any other f_phi: its own recurrence) or model (f_phi's own
    recurrence from the fitted shared start, always)."""
    oracle_seeds: int = field(default=1, metadata=counts(_chooses_among))
    """oracle with PPO: train this many PPO seeds and keep the best of them and the whole-episode planner by theta-error AUC
    on held-out episodes (teaching/oracle_choice.py); 1: one PPO seed, teach.seed."""

    def validate(self) -> None:
        """Raise a UsageError naming the first invalid value and its valid range."""
        if self.task is not None:
            task_class(self.task)  # an unknown name is a usage error listing the tasks
        check_belief(self.belief)
        known = sorted({b for names in TRAINED_BASELINES.values() for b in names})
        one_of("teach.baseline", self.baseline, known)
        for key in ("timesteps", "n_envs", "n_steps", "batch_size", "n_epochs"):
            require(getattr(self, key) >= 1, f"teach.{key}", ">= 1", getattr(self, key))
        require(1 <= self.oracle_seeds <= MAX_ORACLE_SEEDS, "teach.oracle_seeds", f"in 1..{MAX_ORACLE_SEEDS}",
                self.oracle_seeds, "--set teach.oracle_seeds=3")
        candidates = self.oracle_seeds - 1 if _chooses_oracle(self) else 0  # PPO candidate k trains with seed + k x the stride
        check_seed("teach.seed", self.seed, 2**32 - self.n_envs - candidates * ORACLE_SEED_STRIDE)  # numpy's 32-bit seed + env index
        require(self.batch_size >= 2, "teach.batch_size", ">= 2 (PPO normalises advantages over each mini-batch)",
                self.batch_size, set_default("teach.batch_size"))
        require(all(width >= 1 for width in self.net_arch), "teach.net_arch widths", ">= 1", list(self.net_arch),
                f"--set teach.net_arch=[{default_text('teach.net_arch')}]")
        require(0.0 <= self.alpha <= 1.0, "teach.alpha", "in [0, 1]", self.alpha)
        require(0.0 < self.gamma <= 1.0 and self.learning_rate > 0, "teach.gamma",
                "in (0, 1] and teach.learning_rate > 0", f"{self.gamma}, {self.learning_rate}")
        planner_kind(self.planner)  # an unknown name is a usage error listing the kinds
        one_of("teach.warm_start", self.warm_start, WARM_STARTS, "--set teach.warm_start=none")
        for key, ok, rng in (("warm_start_episodes", self.warm_start_episodes >= 1, ">= 1"),
                             ("warm_start_epochs", self.warm_start_epochs >= 1, ">= 1"), ("warm_start_std", self.warm_start_std > 0, "> 0")):
            require(ok, f"teach.{key}", rng, getattr(self, key), f"{set_default(f'teach.{key}')} (the default)")
        self.mpc.validate()


REPORT_FORMATS = ("md", "html", "json")


@dataclass(frozen=True)
class ReportConfig:
    """Settings of `midle report` (the tests' significance levels are fixed in the code and recorded in stats.json)."""

    formats: tuple[str, ...] = REPORT_FORMATS
    """Documents to write: md (report.md), html (report.html); stats.json is always written (json alone: no figures)."""
    episodes: int = 3
    """Demos episodes drawn in the true-vs-predicted theta figure."""
    trajectories: int = 3
    """Episodes per panel in the arm trajectory figures."""
    strip: bool = True
    """Embed a rendered frame strip of an arm episode (needs MUJOCO_GL=egl or osmesa; skipped with a note otherwise)."""
    dpi: int = 110
    """Resolution of the PNG figures."""

    def __post_init__(self) -> None:
        # one order and no repeats, so that md,html and html,md,md name the same report
        if isinstance(self.formats, (tuple, list)):  # any other type is coerce's error to report
            known = tuple(f for f in REPORT_FORMATS if f in self.formats)
            object.__setattr__(self, "formats", known + tuple(dict.fromkeys(f for f in self.formats if f not in REPORT_FORMATS)))

    def validate(self) -> None:
        """Raise a UsageError naming the first invalid value and its valid range."""
        unknown = [f for f in self.formats if f not in REPORT_FORMATS]
        require(not unknown and bool(self.formats), "report.formats",
                f"a non-empty list of {', '.join(REPORT_FORMATS)}", list(self.formats), "--format md,html,json")
        for key in ("episodes", "trajectories"):
            require(getattr(self, key) >= 1, f"report.{key}", ">= 1", getattr(self, key))
        require(30 <= self.dpi <= 600, "report.dpi", "in 30..600", self.dpi)


@dataclass(frozen=True)
class EvaluateConfig:
    """Settings of `midle evaluate` (the task and the true learner come from the policies)."""

    task: str | None = None
    """Task whose policies to evaluate; None: the newest policy's task."""
    learner: str | None = None
    """Run against another learner family (with the task's defaults) to test robustness; None: the demos' learner."""
    seeds: int = 20
    """Evaluation seeds per baseline."""
    seed: int = 0
    """First seed; seed s runs with seed + s."""
    episodes: int = 10
    """Episodes per seed."""
    alpha: float = 0.5
    """Shared-control weight of the robot (paper: 0.5)."""
    physics: str = "linear"
    """True physics: linear or mujoco (robot-arm only)."""
    random_scale: float | None = None
    """Std of the Random baseline's perturbation of uH; None: the task's assist_scale."""
    people: str = field(default=DEMOS, metadata=counts(lambda c: c.people != PRIOR))
    """Evaluated people's theta_0: demos (each drawn with the spread of the task's demos) or prior (all at the task's theta_0)."""
    streams: str = field(default=SEPARATE, metadata=counts(lambda c: c.streams != SHARED_STREAMS))
    """Evaluation seeds' random streams: separate (apart from teach's environments) or shared (seed s is teach's env s)."""
    backend: str = field(default="local", metadata=counts(never))
    """Where jobs run: local (process pool) or dask; results are identical."""
    scheduler: str | None = field(default=None, metadata=counts(never))
    """Dask scheduler address (tcp://host:port); None: a LocalCluster on 127.0.0.1."""
    workers: int = field(default=2, metadata=counts(never))
    """Processes (local) or Dask workers to start."""
    connect_timeout: float = field(default=10.0, metadata=counts(never))
    """Seconds to wait for the Dask scheduler at ``scheduler`` to answer before giving up."""

    def validate(self) -> None:
        """Raise a UsageError naming the first invalid value and its valid range."""
        if self.task is not None:
            task_class(self.task)  # an unknown name is a usage error listing the tasks
        require(self.connect_timeout > 0, "evaluate.connect_timeout", "> 0 seconds",  # also refuses nan
                self.connect_timeout, set_default("evaluate.connect_timeout"))
        for key in ("seeds", "episodes", "workers"):
            require(getattr(self, key) >= 1, f"evaluate.{key}", ">= 1", getattr(self, key),
                    f"--{key} with a positive number")
        check_seed("evaluate.seed", self.seed, MAX_SEED - self.seeds - max(RANDOM_STREAM_OFFSET, HIGHEST_OFFSET))  # seed + s, + a stream's
        for key, values in (("people", PEOPLE), ("streams", STREAMS)):
            one_of(f"evaluate.{key}", getattr(self, key), values, f"--set evaluate.{key}={values[0]}")
        require(0.0 <= self.alpha <= 1.0, "evaluate.alpha", "in [0, 1]", self.alpha)
        require(self.backend in ("local", "dask"), "evaluate.backend", "local or dask", f"'{self.backend}'")
        require(self.random_scale is None or not self.random_scale < 0, "evaluate.random_scale", ">= 0",
                self.random_scale)
        if self.task is not None:
            check_physics(self.task, self.physics)


STAGE_CONFIGS: dict[str, type] = {"simulate": SimulateConfig, "ingest": IngestConfig, "fit": FitConfig, "teach": TeachConfig,
                                  "evaluate": EvaluateConfig, "report": ReportConfig}


def resolve(stage: str, **layers: Any) -> Resolved[Any]:
    """The settings of the stage named ``stage``: ``settings.resolve_layers`` over STAGE_CONFIGS, with its keyword arguments."""
    return resolve_layers(stage, STAGE_CONFIGS, **layers)


def resolve_stage(cls: type[C], layers: Layers, *, uses_learner: bool = False, task_base: TaskRecord | None = None) -> Resolved[C]:
    """``resolve`` for the stage whose config class is ``cls``, typed by it."""
    stage = next(name for name, config in STAGE_CONFIGS.items() if config is cls)
    resolved = resolve(stage, flags=layers.flags, sets=list(layers.sets), config_file=layers.config_file, env=layers.env,
                       uses_learner=uses_learner, task_base=task_base, task_file=layers.task_file)
    stage_cfg: C = resolved.stage  # STAGE_CONFIGS[stage] is cls, so resolve built a cls
    return Resolved(stage_cfg, resolved.task, resolved.learner)
