# mypy: disable-error-code="valid-type"
"""Experts, training methods and optimisers (the `train` block's parts).

Experts may read privileged simulator state; policies see only their declared
observations. Each expert lists the task kinds it demonstrates in `handles`,
so a `train` block may give several experts and the runtime picks, per world,
the first that handles the world's task.
"""

from __future__ import annotations

from typing import ClassVar, Literal

from pydantic import Field

from compodsl.registry import Params, register
from compodsl.vocabulary.types import Calls, Decl, Expr, Positive, PositiveInt, Probability


class ExpertParams(Params):
    """Fields every expert takes: exploration noise on its actions."""

    handles: ClassVar[tuple[str, ...]] = ()
    noise: Probability = 0.0


# ---- experts ---------------------------------------------------------------------
@register("expert", "reach_osc")
class ReachOsc(ExpertParams):
    """Operational-space reach controller (damped least squares on the
    backend's Jacobian, torque output) towards the task's target (§3.4.3)."""

    handles = ("reach",)
    gain: Positive = 8.0
    damping: Positive = 0.05


@register("expert", "push_waypoints")
class PushWaypoints(ExpertParams):
    """Push a block to its goal on the reach controller, the force through the
    block's centre: line up `offset` metres behind the contact point that
    pushes it towards the goal, going round it on the robot's side at up to
    `speed` m/s, then push at up to `push_speed` m/s (§3.4.4, §3.4.5)."""

    handles = ("push",)
    gain: Positive = 8.0
    offset: Positive = 0.12
    speed: Positive = 0.3
    push_speed: Positive = 0.3


@register("expert", "drawer_waypoints")
class DrawerWaypoints(ExpertParams):
    """Slide a drawer through waypoints: reach the face that the task's
    direction pushes against, `offset` metres clear of it, at up to `speed`
    m/s, then move along the slide axis by the task's distance at up to
    `push_speed` m/s (§3.4.4)."""

    handles = ("slide",)
    gain: Positive = 8.0
    offset: Positive = 0.05
    speed: Positive = 0.3
    push_speed: Positive = 0.3


@register("expert", "peg_insertion")
class PegInsertion(ExpertParams):
    """Align the fingertip peg `hover` metres above the hole, then descend
    at `speed` m/s (§3.4.5)."""

    handles = ("insert",)
    gain: Positive = 8.0
    hover: Positive = 0.1
    speed: Positive = 0.1


@register("expert", "grasp_heuristic")
class GraspHeuristic(ExpertParams):
    """Scripted grasping with privileged object poses (§5.5, App. A.2): move
    above an object (the goal object for instance grasping, a random one
    otherwise), descend, close, lift. `noise` perturbs the grasp point."""

    handles = ("grasp",)
    target: Literal["goal", "random"] = "random"
    descend: Positive = 0.25
    lift: Positive = 0.2


@register("expert", "pour_demo")
class PourDemo(ExpertParams):
    """A scripted stand-in for the kinesthetic pouring demonstrations
    (§4.5.2): carry the bottle over the mug and tilt it."""

    handles = ("pour",)
    speed: Positive = 0.2


@register("expert", "sweep_demo")
class SweepDemo(ExpertParams):
    """A scripted stand-in for the kinesthetic sweeping demonstrations
    (§4.5.5): approach the orange from the side away from the dustpan and
    sweep it in along the line between them."""

    handles = ("sweep",)
    speed: Positive = 0.2
    offset: Positive = 0.08


@register("expert", "pick_place_planner")
class PickPlacePlanner(ExpertParams):
    """Plans each skill of a pick-and-place task (§6.4.2): lift the lid off
    first when the object is in the box, place, put the lid back."""

    handles = ("pick_place", "imitate")
    successful_only: bool = True


# ---- methods ---------------------------------------------------------------------
@register("method", "supervised")
class Supervised(Params):
    """Regress all training worlds jointly onto the expert's actions, with
    `dagger` relabelling rounds (the supervised phase of guided policy search,
    §3.4.1); `noise` perturbs the expert's rollouts."""

    dagger: int = Field(default=0, ge=0)
    noise: Probability = 0.0


@register("init", "composed")
class Composed(Params):
    """Start from the trained modules composed for the world (§3.4.4)."""


@register("init", "scratch")
class Scratch(Params):
    """Start from freshly initialised weights (Fig 3.7: "random
    initialization")."""


@register("method", "ppo")
class Ppo(Params):
    """PPO fine-tuning (§3.4.4, Fig 3.7): from a composed initialisation, a
    `wrong(...)` module swap, or from scratch; `shaping = false` drops the
    cost's `shaping(...)` terms."""

    init: Calls("composed", "scratch", "wrong", "random")
    shaping: bool = False
    steps_per_update: PositiveInt = 2048
    epochs: PositiveInt = 10
    minibatch: PositiveInt = 64
    clip: float = Field(default=0.2, gt=0, lt=1)
    gamma: float = Field(default=0.99, gt=0, le=1)
    lam: float = Field(default=0.95, ge=0, le=1)
    entropy: float = Field(default=0.0, ge=0)
    #: The Gaussian head's initial standard deviation, as a fraction of half
    #: the actuator range (it is learnt from there, one per action dimension).
    std: float = Field(default=0.3, gt=0)


@register("method", "fit_attention")
class FitAttention(Params):
    """Learn the task-specific attention W (§4.4.2): train `predictor` (an
    architecture on [ν, robot state]) to predict the next `action` or the
    end-effector's motion (`ee_motion`) from demonstrations, soft attention."""

    predictor: Decl("arch")
    target: Literal["action", "ee_motion"] = "ee_motion"


@register("method", "metric_learning")
class MetricLearning(Params):
    """Train embeddings from the train block's constraints alone (§5.3:
    Grasp2Vec on grasp triples); `successful_only` keeps only episodes in
    which something was grasped."""

    successful_only: bool = True


@register("method", "goal_q_learning")
class GoalQLearning(Params):
    """Goal-conditioned Q-learning for instance grasping (§5.4, Algorithm 2).

    Q(s, a, g) is the `critic` architecture on the policy module's inputs and
    the action; actions maximise it by cross-entropy search started at the
    policy module's output, which is trained towards the maximiser. `labels`
    choose the relabelling: `posthoc` (PL), `embedding` similarity (ES,
    rewarded by `reward`, e.g. a `let` of `dot(phi_o(...), phi_o(...))`),
    `auxiliary` goals (Aux), `oracle` (true object identity). `goals` is the
    goal set's size (10 in Algorithm 2), `gamma` the discount. What the goal
    conditions on (its image or `phi_o(g)`) is the module graph's choice."""

    critic: Decl("arch")
    labels: list[Literal["posthoc", "embedding", "auxiliary", "oracle"]] = ["posthoc", "embedding"]
    reward: Expr | None = None
    goals: PositiveInt = 10
    gamma: float = Field(default=0.9, gt=0, le=1)


@register("method", "cpv")
class Cpv(Params):
    """One-shot imitation with compositional plan vectors (§6.3): the policy,
    conditioned on `g(ref) - g(progress)`, is trained on the train block's
    `constraints` (imitation, homomorphism, pair), each training sample one
    task's reference and demonstration in two random worlds (`demos` of them)."""


# ---- optimisers ------------------------------------------------------------------
@register("optimizer", "adam")
class Adam(Params):
    """Adam (§3.4.3: lr 1e-3, weight decay 0.005; §4.4.2)."""

    lr: Positive = 1e-3
    weight_decay: float = Field(default=0.0, ge=0)
    betas: tuple[float, float] = (0.9, 0.999)


@register("optimizer", "sgd")
class Sgd(Params):
    """Stochastic gradient descent with momentum (an alternative to the
    thesis' Adam, §4.4.2)."""

    lr: Positive = 1e-2
    momentum: float = Field(default=0.0, ge=0, lt=1)
    weight_decay: float = Field(default=0.0, ge=0)
