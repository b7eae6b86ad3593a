"""The search convention: what the expert does while the target is out of view.

The paper's expert always knows where the target is, so a policy cloned from it has no
label for an empty heatmap: whatever it does there, it learned from states where the target
was in view. Here the expert does not use that privileged knowledge until it has seen the
target. While the target has not been in view for `confirm_frames` consecutive control
steps, it holds its position and altitude and yaws at `yaw_rate` rad/s in a fixed
`direction` (+1: counter-clockwise seen from above, -1: clockwise). Once the target is
confirmed it tracks a reference to the goal (planned with RRT* from the pose where it
confirmed, or a training branch's), as every other flight does.

The search command is a function of the current state only (hold here, keep turning), so
the expert stage, the augmentation and DAgger's relabelling give an empty heatmap one and
the same label.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from singer.expert.reference import Reference
from singer.sim import frames


@dataclass(frozen=True)
class SearchRule:
    yaw_rate: float = 0.6          # rad/s: about 10 s a full turn
    direction: int = 1             # +1 counter-clockwise (seen from above), -1 clockwise
    confirm_frames: int = 3        # consecutive steps with the target in view before planning
    horizon_s: float = 2.0         # length of the hold-and-turn reference handed to the MPC

    def __post_init__(self):
        if not (np.isfinite(self.yaw_rate) and 0 < self.yaw_rate <= frames.RATE_BOUND):
            raise ValueError(f"search yaw_rate must be in (0, {frames.RATE_BOUND}] rad/s, got {self.yaw_rate!r}")
        if self.direction not in (1, -1):
            raise ValueError(f"search direction must be +1 or -1, got {self.direction!r}")
        if int(self.confirm_frames) < 1:
            raise ValueError(f"search confirm_frames must be >= 1, got {self.confirm_frames!r}")
        if not self.horizon_s > 0:
            raise ValueError(f"search horizon_s must be positive, got {self.horizon_s!r}")

    @classmethod
    def from_config(cls, cfg) -> "SearchRule":
        return cls(yaw_rate=float(cfg["yaw_rate_rps"]), direction=int(cfg["direction"]),
                   confirm_frames=int(cfg["confirm_frames"]))

    def full_turn_s(self) -> float:
        return 2 * np.pi / self.yaw_rate


def hold_and_turn_reference(state, rule: SearchRule, rate_hz: int = frames.CONTROL_HZ) -> Reference:
    """From `state`: stay at its position (altitude included), level, yawing at the rule's
    rate in its direction from the current heading; the inputs are hover thrust and that
    yaw rate. Time 0 is now."""
    state = np.asarray(state, dtype=np.float64)
    n = max(2, int(round(rule.horizon_s * rate_hz)) + 1)
    t = np.arange(n) / rate_hz
    rate = rule.direction * rule.yaw_rate
    yaw = float(frames.quat_to_yaw(state[frames.QUAT])) + rate * t
    x = np.zeros((n, frames.STATE_DIM))
    x[:, frames.POS] = state[frames.POS]
    x[:, frames.QUAT] = frames.yaw_to_quat(yaw)
    u = np.zeros((n, frames.INPUT_DIM))
    u[:, 0] = frames.HOVER_THRUST
    u[:, 3] = rate
    return Reference(t=t, x=x, u=u)


class SearchPhase:
    """Counts consecutive in-view steps; `searching` until `confirm_frames` of them.

    Once confirmed it stays confirmed (losing the target afterwards is the tracking
    expert's business, as in the paper's flights), and `confirmed_at` is the time it happened."""

    def __init__(self, rule: SearchRule):
        self.rule = rule
        self.reset()

    def reset(self, in_view_at_start: bool = False, t: float = 0.0) -> None:
        """A flight that starts with the target in view is confirmed at once: its expert
        never searches (the paper's branch starts, whose demonstrations track from step 0)."""
        self._streak = 0
        self.confirmed_at: float | None = float(t) if in_view_at_start else None

    @property
    def searching(self) -> bool:
        return self.confirmed_at is None

    def update(self, in_view: bool, t: float) -> bool:
        """Book this step's view; returns True on the step the target becomes confirmed."""
        if not self.searching:
            return False
        self._streak = self._streak + 1 if in_view else 0
        if self._streak >= int(self.rule.confirm_frames):
            self.confirmed_at = float(t)
            return True
        return False


class SearchingExpert:
    """The MPC expert under the search convention.

    `command(state, t, in_view)`: while searching, the MPC tracks `hold_and_turn_reference`
    of the current state; after confirmation it tracks `reference` (the goal reference)
    with its clock started at the confirmation, or, when `plan` is given and no reference
    is, the reference `plan(state)` returns at confirmation (RRT* from that pose)."""

    def __init__(self, mpc, rule: SearchRule, reference: Reference | None = None, plan=None):
        if reference is None and plan is None:
            raise ValueError("SearchingExpert needs a goal reference or a planner")
        self.mpc = mpc
        self.rule = rule
        self.phase = SearchPhase(rule)
        self.goal_reference = reference
        self._plan = plan

    def reset(self) -> None:
        self.mpc.reset()
        self.phase.reset()

    def start(self, state, in_view: bool, t: float = 0.0) -> None:
        """Begin a flight: one that starts with the target in view does not search (as the
        rollout labels: `singer.learn.rollout.fly_policy_batch` with a search rule)."""
        self.phase.reset(in_view, t)
        if not self.phase.searching and self.goal_reference is None:
            self.goal_reference = self._plan(np.asarray(state, dtype=np.float64))

    @property
    def searching(self) -> bool:
        return self.phase.searching

    def command(self, state, t: float, in_view: bool, params=None) -> np.ndarray:
        if self.phase.update(bool(in_view), t):
            if self.goal_reference is None:
                self.goal_reference = self._plan(np.asarray(state, dtype=np.float64))
            # The turn's warm start does not fit the goal reference.
            self.mpc.reset()
        if self.phase.searching:
            # A fresh hold-and-turn window each step: the label depends on the state alone.
            return self.mpc.command(state, hold_and_turn_reference(state, self.rule), 0.0, params)
        return self.mpc.command(state, self.goal_reference, float(t) - self.phase.confirmed_at, params)


def rrt_planner(field, goal, centroid, *, seed: int, altitude_band, clearance: float, speed: float,
                hover_s: float):
    """`plan(state) -> Reference`: RRT* from the state's position to `goal`, time-parameterized
    as every training branch is (facing `centroid` on arrival). Raises PlanningError when no
    path is found."""
    from singer.expert.plan import PlanningError, plan_paths
    from singer.expert.trajectory import time_parameterize

    def plan(state):
        start = np.asarray(state, dtype=np.float64)[frames.POS].copy()
        start[2] = float(np.clip(start[2], altitude_band[0], altitude_band[1]))
        path = plan_paths(field, [start], goal, seed=seed, altitude_band=altitude_band, clearance=clearance)[0]
        if path is None:
            raise PlanningError(f"no RRT* path from {start.round(2).tolist()} to the goal {np.round(goal, 2).tolist()}")
        return time_parameterize(np.asarray(path), centroid, speed=speed, hover_s=hover_s)

    return plan


@dataclass
class SearchFlight:
    states: np.ndarray      # (T+1, 10)
    commands: np.ndarray    # (T, 4)
    times: np.ndarray       # (T+1,)
    in_view: np.ndarray     # (T+1,) bool
    searching: np.ndarray   # (T,) bool: the command was the search rule's
    confirmed_at: float | None
    outcome: str
    images: list            # the onboard frame (uint8 H x W x 3) at each commanded state, if rendered


def fly_searching_expert(episode, expert: SearchingExpert, params=None) -> SearchFlight:
    """Fly `episode` to its end with `expert` (reset first); the phase of every command."""
    expert.reset()
    commands, searching, images = [], [], []
    first = episode.observe()
    view = episode.target_in_view(first.true_state)
    expert.start(first.state, view, first.t)
    while not episode.done:
        obs = episode.observe()
        if obs.frame is not None:
            images.append(obs.frame.rgb_uint8())
        u = expert.command(obs.state, obs.t, view, params)
        searching.append(expert.searching)
        commands.append(u)
        view = episode.step(u).target_in_view
    log = episode.log()
    return SearchFlight(states=log.states, commands=np.asarray(commands).reshape(-1, frames.INPUT_DIM),
                        times=log.times, in_view=log.in_view, searching=np.asarray(searching, dtype=bool),
                        confirmed_at=expert.phase.confirmed_at, outcome=episode.outcome, images=images)
