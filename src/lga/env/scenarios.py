"""Goal dynamics within an episode: how the landmarks G^t and the assignment z^t evolve.

`NavEnv` owns one `Dynamics` (chosen by `EnvConfig.scenario`) and calls it at the two ends of
an episode's life: `start` at the end of `reset`, `advance` at the end of every `step`. The
order within step t is

    the agents act on (G^t, z^t) -> physics -> reward r^t = -|p_i^{t+1} - G^t_{z_i^t}| - contacts
    -> the scenario advances to z^{t+1} (from G^t, z^t and p^{t+1}), then to G^{t+1}

so the reward measures the distance, after the move, to the landmark the agent was acting on,
where it was when the agent chose its action. After the last step nothing advances: the final
distance is to the last goal acted on.

Scenarios (their parameters are `EnvConfig` fields). z^0 is the env's: a uniformly random
injective map for K >= N, a balanced one for K < N (every landmark held by floor(N / K) or
ceil(N / K) agents; lga.env.navenv.balanced_map). static, swap, moving and relay keep that
map's kind (injective stays injective); gather and handoff let agents share a landmark:

- `static`: the paper's. G and z are fixed for the episode.
- `swap`: after each step, with probability `swap_rate`, two agents chosen uniformly among
  the N (N-1) / 2 pairs exchange their landmarks (a transposition, so z stays injective).
  Landmarks without an agent (K > N) are never taken.
- `moving`: every landmark moves at a constant velocity, speed uniform in
  [speed_min, speed_max] units/s and direction uniform, drawn per landmark and episode; it is
  reflected (position mirrored, velocity component negated) at the arena's edge, so it keeps
  its speed and stays in [-arena, arena]^2. z is fixed.
- `relay`: K = m N landmarks; agent i owns m of them (z_i^0 and m - 1 others, drawn uniformly
  per episode) and visits them in turn, cycling: when it ends a step within `relay_radius` of
  its landmark it turns to the next one. Switch times depend on the state, not a clock; the
  owned sets are disjoint, so z is injective at every step. The landmarks are drawn uniformly
  subject to being `relay_separation` apart (whole episodes redrawn), so that no arrival at one
  landmark counts as an arrival at another (which would flip z back and forth every step).
- `gather`: static goals, several agents per landmark (K < N by default: 6 agents, 2
  landmarks). Each agent, with probability `gather_mix`, takes a landmark drawn uniformly and
  independently instead of its place in the balanced map, so a landmark may be held by anything
  from no agent to all N.
- `handoff`: a relay over shared landmarks. Each agent heads for its landmark and, on arriving
  (within `relay_radius`, earning `relay_bonus`), turns to another: with probability
  `handoff_rate` one that another agent still holds (heads to or sits at), drawn uniformly
  among those, else one nobody holds (where none is free, a held one). Landmarks are drawn
  `relay_separation` apart, as in relay.
- `late`: static goals and z, but each agent commits late: for its first `commit_delay` steps
  it acts on a point of its own instead of its landmark, uniform in the disc of radius
  `drift_radius` around its start (drawn per agent and episode; 0: it waits where it started);
  the label z is the landmark it then pursues all along. Only the goal the agents
  act on changes (`acting_goal`); the reward is against z's landmark throughout.

A reset option `schedule=[(0, z_a), (12, z_b), ...]` re-tasks the agents at given steps (each
z holds from its step until the next entry's); it overrides the scenario's own switching (goal
motion goes on). `landmark_vel` [K, 2] or [B, K, 2] fixes the moving landmarks' velocities.

Randomness: a scenario draws from its own CPU generator, seeded from the reset seed through a
`SeedSequence` spawn key. The scene (starts, landmarks, z^0) and the rollout's action noise come
from the env's generator exactly as before, so a static episode is bit for bit the same as
without scenarios, and the same seed gives the same starting scene in every scenario with the
same N and K. Scenario draws happen in a fixed order whatever the options, as the scene's do.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np
import torch

from lga.config import EnvConfig
from lga.env.schedules import batched, schedule_plan

SCENARIO_OPTIONS = ("schedule", "landmark_vel")
_SPAWN_KEY = 0x5CE  # the scenario generator's branch of the reset seed
_UNSEEDED = torch.Generator().initial_seed()  # torch's default seed, for a reset without one
MAX_REDRAWS = 2000  # relay: landmark redraws per reset; the config keeps acceptance above 2 %

class Scene(Protocol):
    """What the dynamics read and replace of the env's state (lga.env.navenv.NavState)."""

    pos: torch.Tensor  # [B, N, 2]
    goals: torch.Tensor  # [B, K, 2] G^t
    assignment: torch.Tensor  # [B, N] long z^t
    t: int


def scenario_seed(seed: int) -> int:
    """The scenario generator's seed for an env reset with `seed` (independent of the scene's).

    Args:
        seed: the reset seed (taken modulo 2^64).

    Returns:
        A 32-bit seed from a SeedSequence branch (spawn key 0x5CE) of `seed`.
    """
    return int(np.random.SeedSequence(int(seed) % 2**64, spawn_key=(_SPAWN_KEY,)).generate_state(1)[0])


class Dynamics:
    """The static scenario (the paper's), and what every scenario shares: seeding, the
    schedule, and the order of `advance` (switch, then move).
    """

    def __init__(self, config: EnvConfig, batch_size: int, device: torch.device,
                 dtype: torch.dtype) -> None:
        self.config, self.batch_size, self.device, self.dtype = config, batch_size, device, dtype
        self.generator = torch.Generator()  # on CPU, like the env's
        self.generator.manual_seed(scenario_seed(_UNSEEDED))
        self._plan: torch.Tensor | None = None  # [H, B, N] z^t of a schedule

    def start(self, scene: Scene, seed: int | None, options: dict[str, Any]) -> None:
        """Called at the end of NavEnv.reset with the fresh scene: draw the episode's dynamics
        and apply a schedule's z^0. Everything is checked before the scene changes.

        Args:
            scene: the env's fresh state (t = 0); a schedule replaces its assignment, relay may
                redraw its landmarks.
            seed: the reset seed; it reseeds the scenario generator (scenario_seed); None goes
                on with its stream.
            options: the reset options; this reads "schedule", "landmark_vel", "assignment"
                and "landmark_pos".

        Raises:
            ValueError: both "assignment" and "schedule", a bad schedule, or an option the
                scenario does not take.
        """
        if seed is not None:
            self.generator.manual_seed(scenario_seed(seed))
        schedule = options.get("schedule")
        if schedule is not None and options.get("assignment") is not None:
            raise ValueError("give either options['assignment'] (one z for the episode) or "
                             "options['schedule'] (z per step range), not both")
        plan = None if schedule is None else schedule_plan(schedule, self.batch_size, self.config)
        self._start(scene, options)
        self._plan = None if plan is None else plan.to(self.device)
        if self._plan is not None:
            scene.assignment = self._plan[0].clone()

    def advance(self, scene: Scene) -> None:
        """Called at the end of NavEnv.step (scene.t already counts it): z^t -> z^{t+1} from
        (G^t, z^t, p^{t+1}), then G^t -> G^{t+1}. Nothing advances after the last step.

        Args:
            scene: the env's state after the move; its goals and assignment are replaced.
        """
        if scene.t >= self.config.horizon:
            return
        z_next = self._switch(scene) if self._plan is None else self._plan[scene.t].clone()
        if z_next is not scene.assignment:  # the same tensor: nobody turned (the static scenario)
            self._switched(scene.assignment != z_next)
        scene.goals = self._move(scene.goals)
        scene.assignment = z_next

    def acting_goal(self, scene: Scene, goal: torch.Tensor) -> torch.Tensor:
        """The goal each agent acts on at step scene.t  [B, N, 2], given its landmark G_{z_i}
        [B, N, 2]: the landmark itself except where a scenario says otherwise (late).

        Args:
            scene: the env's state before the agents act.
            goal: [B, N, 2] G^t_{z_i^t}.

        Returns:
            [B, N, 2] the goal the policy is given (here: `goal`).
        """
        return goal

    def reward_bonus(self, goal_distance: torch.Tensor) -> torch.Tensor | None:
        """What the scenario adds to the reward of this step [B, N] (None: nothing), from each
        agent's distance after the move to the landmark it acted on [B, N].

        Args:
            goal_distance: [B, N] |p_i^{t+1} - G^t_{z_i^t}|.

        Returns:
            [B, N] to add to the reward, or None (here: the static scenario adds nothing).
        """
        return None

    def _switched(self, changed: torch.Tensor) -> None:
        """Which agents [B, N] turn to another landmark after this step."""

    # What a scenario changes; the static one changes nothing.
    def _start(self, scene: Scene, options: dict[str, Any]) -> None:
        if options.get("landmark_vel") is not None:
            raise ValueError(f"options['landmark_vel'] needs the moving scenario (this env is "
                             f"{self.config.scenario!r}); use EnvConfig(scenario='moving')")

    def _switch(self, scene: Scene) -> torch.Tensor:
        return scene.assignment

    def _move(self, goals: torch.Tensor) -> torch.Tensor:
        return goals


class Swap(Dynamics):
    """With probability swap_rate per step, two agents chosen uniformly exchange landmarks."""

    def __init__(self, config: EnvConfig, batch_size: int, device: torch.device,
                 dtype: torch.dtype) -> None:
        super().__init__(config, batch_size, device, dtype)
        first, second = torch.triu_indices(config.n_agents, config.n_agents, offset=1)
        self._pairs = torch.stack([first, second], dim=1)  # [P, 2] agent pairs i < j

    def _switch(self, scene: Scene) -> torch.Tensor:
        b, g = self.batch_size, self.generator
        fire = torch.rand(b, generator=g, dtype=torch.float64) < self.config.swap_rate  # [B]
        pair = torch.randint(len(self._pairs), (b,), generator=g)  # [B] drawn whether or not it fires
        who = self._pairs[pair].to(self.device)  # [B, 2] the two agents
        z = scene.assignment
        swapped = z.scatter(1, who, z.gather(1, who.flip(1)))  # z_i <-> z_j
        return torch.where(fire.to(self.device)[:, None], swapped, z)


class Moving(Dynamics):
    """Landmarks at constant velocity, reflected at the arena's edge."""

    def _start(self, scene: Scene, options: dict[str, Any]) -> None:
        c, g = self.config, self.generator
        b, k = self.batch_size, c.n_goals
        speed = c.speed_min + (c.speed_max - c.speed_min) * torch.rand(b, k, generator=g, dtype=torch.float64)
        angle = 2 * math.pi * torch.rand(b, k, generator=g, dtype=torch.float64)
        vel = speed[..., None] * torch.stack([torch.cos(angle), torch.sin(angle)], dim=-1)  # [B, K, 2]
        if options.get("landmark_vel") is not None:
            vel = batched(options["landmark_vel"], (b, k, 2), "options['landmark_vel']", torch.float64)
        self.velocity = vel.to(device=self.device, dtype=self.dtype)  # [B, K, 2] units/s

    def _move(self, goals: torch.Tensor) -> torch.Tensor:
        a = self.config.arena
        x = goals + self.velocity * self.config.dt  # [B, K, 2]
        # One mirror per step suffices while |v| dt < 2 arena (EnvConfig checks; 0.04 against 2).
        above, below = x > a, x < -a
        x = torch.where(above, 2 * a - x, torch.where(below, -2 * a - x, x))
        self.velocity = torch.where(above | below, -self.velocity, self.velocity)
        return x


class Relay(Dynamics):
    """Each agent visits its own m = K / N landmarks in turn, turning on arrival.

    An arrival (entering the relay_radius of the landmark acted on) earns relay_bonus: with the
    distance alone, hovering just outside the radius of a first landmark would beat visiting
    them (the next landmark is far), and the reward would rank a policy that never arrives
    above the expert.
    """

    inside: torch.Tensor  # [B, N] bool: within relay_radius of the landmark acted on

    def reward_bonus(self, goal_distance: torch.Tensor) -> torch.Tensor:
        """relay_bonus for each agent that entered the relay_radius of its landmark in this step
        (it was outside after the last step, or has just turned to this landmark).

        Args:
            goal_distance: [B, N] |p_i^{t+1} - G^t_{z_i^t}|.

        Returns:
            [B, N] relay_bonus or 0, in goal_distance's dtype.
        """
        inside = goal_distance < self.config.relay_radius  # [B, N]
        entered = inside & ~self.inside
        self.inside = inside
        return self.config.relay_bonus * entered.to(goal_distance.dtype)

    def _switched(self, changed: torch.Tensor) -> None:
        self.inside = self.inside & ~changed  # the new landmark is not yet entered

    def _start(self, scene: Scene, options: dict[str, Any]) -> None:
        super()._start(scene, options)
        if options.get("landmark_pos") is None:
            scene.goals = self._separated(scene.goals)
        b, n, k = self.batch_size, self.config.n_agents, self.config.n_goals
        m = k // n
        z0 = scene.assignment.cpu()  # [B, N]
        keys = torch.rand(b, k, generator=self.generator, dtype=torch.float64)
        keys = keys.scatter(1, z0, math.inf)  # the landmarks held at t = 0 sort last
        free = torch.argsort(keys, dim=1)[:, : (m - 1) * n]  # [B, (m-1) N] in random order
        # owned[b, j, i]: agent i's j-th landmark (j = 0 is z^0); disjoint across agents.
        self.owned = torch.cat([z0[:, None, :], free.view(b, m - 1, n)], dim=1).to(self.device)
        self.leg = torch.zeros(b, n, dtype=torch.long, device=self.device)  # [B, N] index into owned
        self.inside = torch.zeros(b, n, dtype=torch.bool, device=self.device)  # within the radius

    def _separated(self, goals: torch.Tensor) -> torch.Tensor:
        """The landmarks G^0 [B, K, 2], each episode with a pair closer than relay_separation
        redrawn whole (uniform, by rejection) until none is: conditionally uniform landmarks.
        """
        c, b = self.config, self.batch_size
        pos = goals.cpu().double()
        eye = torch.eye(c.n_goals, dtype=torch.bool)
        for _ in range(MAX_REDRAWS):
            dist = torch.cdist(pos, pos).masked_fill(eye, math.inf)  # [B, K, K]
            close = (dist < c.relay_separation).flatten(1).any(1)  # [B]
            if not bool(close.any()):
                return pos.to(device=goals.device, dtype=goals.dtype)
            draw = torch.rand(b, c.n_goals, 2, generator=self.generator, dtype=torch.float64)
            fresh = (draw * 2 - 1) * c.arena
            pos = torch.where(close[:, None, None], fresh, pos)
        raise ValueError(f"relay: no {c.n_goals} landmarks at least {c.relay_separation} apart "
                         f"after {MAX_REDRAWS} draws; use a smaller --relay-separation")

    def _switch(self, scene: Scene) -> torch.Tensor:
        m = self.owned.shape[1]
        goal = torch.gather(scene.goals, 1, scene.assignment[..., None].expand(-1, -1, 2))  # [B, N, 2]
        reached = torch.linalg.vector_norm(scene.pos - goal, dim=-1) < self.config.relay_radius
        self.leg = torch.where(reached, (self.leg + 1) % m, self.leg)
        return torch.gather(self.owned, 1, self.leg[:, None, :]).squeeze(1)  # [B, N]


class Gather(Dynamics):
    """Static goals shared by several agents: a share gather_mix of the agents re-draw their
    landmark uniformly and independently.
    """

    def _start(self, scene: Scene, options: dict[str, Any]) -> None:
        super()._start(scene, options)
        b, n, k = self.batch_size, self.config.n_agents, self.config.n_goals
        redraw = torch.rand(b, n, generator=self.generator, dtype=torch.float64) < self.config.gather_mix
        fresh = torch.randint(k, (b, n), generator=self.generator)  # drawn whether or not used
        if options.get("assignment") is None:
            scene.assignment = torch.where(redraw, fresh, scene.assignment.cpu()).to(self.device)


def crowd_radius(assignment: torch.Tensor, n_goals: int, agent_radius: float) -> torch.Tensor:
    """How far from its landmark an agent may sit because others share it  [B, N]: 0 alone, and
    for n > 1 agents on one landmark agent_radius / sin(pi / n), the radius of the ring on which
    n agents of that radius fit side by side (0.15 for two agents of mpe2's radius, 0.17 for three).

    Args:
        assignment: [B, N] long z.
        n_goals: K.
        agent_radius: the agents' radius.

    Returns:
        [B, N] float64 distances, on assignment's device.
    """
    onehot = torch.nn.functional.one_hot(assignment, n_goals)  # [B, N, K]
    sharing = onehot.sum(-2, keepdim=True).expand_as(onehot).gather(-1, assignment[..., None])[..., 0]
    n = sharing.double()
    return torch.where(sharing > 1, agent_radius / torch.sin(math.pi / n.clamp_min(2)), 0.0)


class Handoff(Relay):
    """A relay over shared landmarks: an arriving agent turns to one another agent holds with
    probability handoff_rate, else to a free one. An agent sharing its landmark arrives within
    relay_radius of the ring the sharers fit on (`crowd_radius`), as no two can sit at its centre.
    """

    reach: torch.Tensor  # [B, N] relay_radius + crowd_radius of the current z

    def reward_bonus(self, goal_distance: torch.Tensor) -> torch.Tensor:
        """relay_bonus for each agent that entered its arrival radius in this step."""
        inside = goal_distance < self.reach.to(goal_distance.dtype)  # [B, N]
        entered = inside & ~self.inside
        self.inside = inside
        return self.config.relay_bonus * entered.to(goal_distance.dtype)

    def _start(self, scene: Scene, options: dict[str, Any]) -> None:
        Dynamics._start(self, scene, options)
        if options.get("landmark_pos") is None:
            scene.goals = self._separated(scene.goals)
        b, n = self.batch_size, self.config.n_agents
        self.inside = torch.zeros(b, n, dtype=torch.bool, device=self.device)
        self.reach = self._reach(scene.assignment)

    def _reach(self, z: torch.Tensor) -> torch.Tensor:
        c = self.config
        return c.relay_radius + crowd_radius(z, c.n_goals, c.agent_radius)

    def _switch(self, scene: Scene) -> torch.Tensor:
        b, n, k = self.batch_size, self.config.n_agents, self.config.n_goals
        g = self.generator
        held_draw = torch.rand(b, n, generator=g, dtype=torch.float64)  # [B, N] held or free
        keys = torch.rand(b, n, k, generator=g, dtype=torch.float64)  # [B, N, K] which one
        z = scene.assignment.cpu()  # [B, N]
        goal = torch.gather(scene.goals, 1, scene.assignment[..., None].expand(-1, -1, 2))  # [B, N, 2]
        reached = (torch.linalg.vector_norm(scene.pos - goal, dim=-1) < self.reach.to(goal.dtype)).cpu()
        onehot = torch.nn.functional.one_hot(z, k).bool()  # [B, N, K] agent i holds k
        count = onehot.sum(1, keepdim=True)  # [B, 1, K] agents holding k
        own = onehot
        held = (count - onehot.long()) > 0  # [B, N, K] another agent holds k
        held_other = held & ~own
        free = (count == 0).expand(b, n, k) & ~own
        want_held = (held_draw < self.config.handoff_rate)[..., None]  # [B, N, 1]
        has_held, has_free = held_other.any(-1, keepdim=True), free.any(-1, keepdim=True)
        pick_held = (want_held & has_held) | ~has_free
        choice = torch.where(pick_held, held_other, free)  # [B, N, K] the candidates
        nxt = keys.masked_fill(~choice, -1.0).argmax(-1)  # [B, N] uniform among them
        z_next = torch.where(reached, nxt, z).to(self.device)
        self.reach = self._reach(z_next)
        return z_next


class Late(Dynamics):
    """Static goals, late commitment: for its first commit_delay steps each agent drifts toward
    a point of its own, uniform in the disc of radius drift_radius around its start (0: it waits).
    """

    def _start(self, scene: Scene, options: dict[str, Any]) -> None:
        super()._start(scene, options)
        c = self.config
        draw = torch.rand(self.batch_size, c.n_agents, 2, generator=self.generator, dtype=torch.float64)
        radius = c.drift_radius * torch.sqrt(draw[..., 0])  # uniform over the disc
        angle = 2 * math.pi * draw[..., 1]
        offset = radius[..., None] * torch.stack([torch.cos(angle), torch.sin(angle)], -1)  # [B, N, 2]
        decoy = (scene.pos.cpu().double() + offset).clamp(-c.arena, c.arena)
        self.decoy = decoy.to(device=self.device, dtype=self.dtype)  # [B, N, 2]

    def acting_goal(self, scene: Scene, goal: torch.Tensor) -> torch.Tensor:
        """The agent's own point during its first commit_delay steps, its landmark after."""
        return self.decoy if scene.t < self.config.commit_delay else goal


DYNAMICS: dict[str, type[Dynamics]] = {"static": Dynamics, "swap": Swap, "moving": Moving, "relay": Relay,
                                       "gather": Gather, "handoff": Handoff, "late": Late}


def make_dynamics(config: EnvConfig, batch_size: int, device: torch.device,
                  dtype: torch.dtype) -> Dynamics:
    """The dynamics of `config.scenario` for an env of `batch_size` episodes.

    Args:
        config: the env; its scenario picks the class (DYNAMICS).
        batch_size: B episodes.
        device: where the scene's tensors live.
        dtype: the scene's float dtype.

    Returns:
        A Dynamics (Dynamics itself for "static"), seeded from torch's default seed until the
        first seeded `start`.
    """
    return DYNAMICS[config.scenario](config, batch_size, device, dtype)
