"""The goal-conditioned decoder pi(a | o, g), chosen from the dataset (`DecoderSpec`).

An encoder reads the observation (vectors as they are; images [C, H, W] through a small
convolutional net), the features beside it and the goal input (the goal relative to the
agent's position where positions are known, else the absolute goal) are appended, and an MLP
head gives either a Gaussian N(mu, Sigma) over continuous actions or a categorical
distribution over discrete ones. Every method sees only log pi(a | o, g) per candidate goal.

To score every candidate goal of an agent-step (`score_goals`), the first layer splits: with the
MLP input x = [e; u] (e: the encoded observation and features, u: the goal input, g - p or g),

    W x + b = (W_e e - W_u p + b) + W_u g,

an observation part computed once per agent-step and a goal part once per (step, goal), so the
E-step never builds [..., N, K, E + G] inputs; the state_dict is the `nn.Sequential` it always was.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import torch
from torch import nn
from torch.distributions import MultivariateNormal

from lga.config import ModelConfig
from lga.data.clipping import clipping_bounds
from lga.data.dataset import Demonstrations
from lga.env.policy_inputs import policy_input

ACT_DIM = 2
IMAGE_FEATURES = 64  # width of the convolutional encoder's output
LOG_SQRT_2PI = math.log(math.sqrt(2 * math.pi))
EGOCENTRIC = "egocentric-image"  # metadata["observation"]["kind"] of `lga generate --obs image`


class Inputs(NamedTuple):
    """What the decoder reads for R rows: obs [R, *obs_shape], features [R, F] or None, and the
    goal input [R, G] (relative to the agent where positions are known).
    """

    obs: torch.Tensor
    features: torch.Tensor | None
    goal: torch.Tensor


@dataclass(frozen=True)
class DecoderSpec:
    """The kind of data a decoder reads and writes, taken from a dataset."""

    obs_shape: tuple[int, ...]
    goal_dim: int = 2
    feature_dim: int = 0
    action_dim: int = ACT_DIM  # continuous actions (ignored when n_actions is set)
    n_actions: int | None = None  # discrete actions: a categorical head over this many
    # lga's egocentric images (lga.env.images.ImageView's fields), rendered from the vector env's
    # observation when the decoder is rolled out there; None for any other data
    render: dict[str, Any] | None = None
    # the goal input is g - p (the data had positions) rather than g; model.pt files from before
    # this was saved were all of the relative kind
    relative_goal: bool = True
    # per action dimension (low, high): the bounds the data's actions are clipped at (None: not
    # clipped there), read off the data by `clipping_bounds`; () for none or discrete actions
    clipped: tuple[tuple[float | None, float | None], ...] = ()

    @classmethod
    def from_demonstrations(cls, demos: Demonstrations) -> DecoderSpec:
        """The decoder a dataset needs: image encoder for [C, H, W] observations, a categorical
        head for discrete actions, and the dataset's goal and feature widths.

        Args:
            demos: the dataset (labels are not read); metadata["observation"] of kind
                EGOCENTRIC makes the spec carry the image view for rendering in the env.

        Returns:
            The spec (action_dim 0 for discrete actions).
        """
        feats = demos.features
        seen = demos.metadata.get("observation", {})
        render = {k: v for k, v in seen.items() if k != "kind"} if seen.get("kind") == EGOCENTRIC else None
        return cls(obs_shape=demos.obs_shape, goal_dim=demos.goal_dim,
                   feature_dim=0 if feats is None else int(feats.shape[-1]),
                   action_dim=0 if demos.discrete else int(demos.actions.shape[-1]),
                   n_actions=demos.n_actions if demos.discrete else None, render=render,
                   relative_goal=demos.positions is not None,
                   clipped=() if demos.discrete else clipping_bounds(demos))

    @classmethod
    def lga_layout(cls, in_dim: int) -> DecoderSpec:
        """lga's own layout: vector observations of in_dim - 2, 2-D goals and forces.

        Args:
            in_dim: the MLP's input width, observation D + 2 for the relative goal.

        Returns:
            The spec of the paper's decoder (no features, continuous 2-D actions).
        """
        return cls(obs_shape=(in_dim - 2,))

    @property
    def image(self) -> bool:
        """Whether observations are images [C, H, W] (read by the conv encoder)."""
        return len(self.obs_shape) == 3

    @property
    def discrete(self) -> bool:
        """Whether actions are indices into n_actions (a categorical head)."""
        return self.n_actions is not None

    def to_dict(self) -> dict[str, Any]:
        """The spec as JSON-able values, for a run's model.pt and config.

        Returns:
            Its fields, obs_shape as a list.
        """
        return {**asdict(self), "obs_shape": list(self.obs_shape)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DecoderSpec:
        """The spec `to_dict` wrote.

        Args:
            d: the spec's fields (obs_shape a list of integers).

        Returns:
            The spec; an unknown field is a TypeError, as for the dataclass itself.
        """
        clipped = tuple(tuple(None if b is None else float(b) for b in pair) for pair in d.get("clipped", ()))
        return cls(**{**d, "obs_shape": tuple(int(x) for x in d["obs_shape"]), "clipped": clipped})


class ConvEncoder(nn.Module):
    """A small conv net for image observations: [..., C, H, W] (uint8 0..255 or float) ->
    [..., IMAGE_FEATURES]; two stride-2 convolutions, then a linear layer.
    """

    def __init__(self, shape: tuple[int, ...]) -> None:
        super().__init__()
        c, h, w = shape
        self.shape = shape
        self.conv = nn.Sequential(nn.Conv2d(c, 16, 4, stride=2, padding=1), nn.ReLU(),
                                  nn.Conv2d(16, 32, 4, stride=2, padding=1), nn.ReLU(), nn.Flatten())
        self.out = nn.Sequential(nn.Linear(32 * (h // 4) * (w // 4), IMAGE_FEATURES), nn.ReLU())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Encode images.

        Args:
            obs: [..., C, H, W] images, uint8 (scaled by 1/255) or float (as they are).

        Returns:
            [..., IMAGE_FEATURES] float32 features (after a ReLU).
        """
        lead = obs.shape[:-3]
        x = obs.reshape(-1, *self.shape)
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        return self.out(self.conv(x)).reshape(*lead, IMAGE_FEATURES)


class GaussianPolicy(nn.Module):
    """Decoder f_phi: (observation, features, goal input) -> Gaussian over continuous actions
    (mean and Cholesky factor) or logits over discrete ones.

    Built from an input width (lga's own layout, the paper's MLP) or a `DecoderSpec`. The
    Gaussian's standard deviations are softplus(raw) + min_std, a floor that keeps the
    likelihood bounded: without it one (o, g) could claim a near-zero variance and dominate
    eq. (7). Where the data's actions are clipped (`DecoderSpec.clipped`) and config.censored,
    the diagonal Gaussian is censored there: an action on a bound scores the probability of
    reaching it, Phi((mu - high) / std), not a density at it, so saturated actions (which any goal
    far enough in their direction explains) do not tell goals apart by the decoder's guess of how
    far past the bound it would have pushed; the deterministic action is the mean clipped to the
    bounds (docs/decisions/clipped-actions.md).
    """

    def __init__(self, spec: int | DecoderSpec, config: ModelConfig | None = None) -> None:
        super().__init__()
        self.spec = spec if isinstance(spec, DecoderSpec) else DecoderSpec.lga_layout(spec)
        self.config = config or ModelConfig()
        s, c = self.spec, self.config
        self.encoder: ConvEncoder | None = ConvEncoder(s.obs_shape) if s.image else None
        obs_width = IMAGE_FEATURES if s.image else int(torch.Size(s.obs_shape).numel())
        self.in_dim = obs_width + s.feature_dim + s.goal_dim
        self.act_dim = s.action_dim
        if s.n_actions is not None:
            n_out = s.n_actions
        else:
            off_diagonal = s.action_dim * (s.action_dim - 1) // 2 if c.covariance == "full" else 0
            n_out = 2 * s.action_dim + off_diagonal
        layers: list[nn.Module] = []
        width = self.in_dim
        for _ in range(c.layers):
            layers += [nn.Linear(width, c.hidden), nn.ReLU()]
            width = c.hidden
        layers.append(nn.Linear(width, n_out))
        self.net = nn.Sequential(*layers)
        # the clipping bounds per dimension (+-inf: none): buffers, so .to(device) moves them once
        # instead of every E-step copying them, and not persistent, so not in state_dict
        bounds = s.clipped if c.censored and s.clipped and not s.discrete else ()
        self.low: torch.Tensor
        self.high: torch.Tensor
        self.register_buffer("low", torch.tensor([-math.inf if b[0] is None else b[0] for b in bounds]),
                             persistent=False)
        self.register_buffer("high", torch.tensor([math.inf if b[1] is None else b[1] for b in bounds]),
                             persistent=False)

    # ------------------------------------------------------------------ inputs

    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """obs [..., *obs_shape] -> [..., E]: the conv encoder's output, or the flat vector.

        Args:
            obs: [..., *obs_shape] observations.

        Returns:
            [..., E] in the model's float dtype: IMAGE_FEATURES for images, prod(obs_shape) else.
        """
        if self.encoder is not None:
            return self.encoder(obs)
        flat = obs.reshape(*obs.shape[:obs.ndim - len(self.spec.obs_shape)], -1)
        return flat.to(self._linears()[0].weight.dtype)  # the model's float type (float32 unless .double())

    def join(self, x: torch.Tensor | Inputs) -> torch.Tensor:
        """The MLP's input [..., in_dim]: a ready vector, or Inputs encoded and concatenated.

        Args:
            x: ready MLP inputs [..., in_dim], or Inputs (encoded and concatenated by `join`).

        Returns:
            [..., in_dim]: a tensor x as it is, else [encode(obs); features; goal].
        """
        if isinstance(x, torch.Tensor):
            return x
        parts = [self.encode(x.obs)] + ([x.features] if x.features is not None else []) + [x.goal]
        return torch.cat(parts, dim=-1)

    # ------------------------------------------------------------------ the MLP, bias and ReLU fused

    def _linears(self) -> list[nn.Linear]:
        return [m for m in self.net if isinstance(m, nn.Linear)]

    def head(self, pre: torch.Tensor) -> torch.Tensor:
        """The first layer's pre-activation [R, hidden] -> raw outputs [R, n_out]: ReLU, then the
        other layers, each one addmm (bias fused) and an in-place ReLU. `pre` is overwritten.

        Args:
            pre: [R, hidden] W_1 x + b_1 of R rows; the ReLU is applied to it in place.

        Returns:
            [R, n_out] the last layer's output (mean, raw std and any off-diagonal terms, or
            unnormalised logits).
        """
        layers = self._linears()
        h = torch.relu_(pre)
        for layer in layers[1:-1]:
            h = torch.relu_(torch.addmm(layer.bias, h, layer.weight.t()))
        last = layers[-1]
        return torch.addmm(last.bias, h, last.weight.t())

    def raw(self, x: torch.Tensor) -> torch.Tensor:
        """MLP inputs [..., in_dim] -> raw outputs [..., n_out].

        Args:
            x: [..., in_dim] MLP inputs.

        Returns:
            [..., n_out] the network's output before any distribution is formed.
        """
        first = self._linears()[0]
        flat = x.reshape(-1, x.shape[-1])
        out = self.head(torch.addmm(first.bias, flat, first.weight.t()))
        return out.view(*x.shape[:-1], out.shape[-1])

    def _std(self, out: torch.Tensor) -> torch.Tensor:
        a = self.act_dim
        return nn.functional.softplus(out[..., a:2 * a]) + self.config.min_std

    # ------------------------------------------------------------------ distributions

    def forward(self, x: torch.Tensor | Inputs) -> tuple[torch.Tensor, torch.Tensor]:
        """x -> (mu [..., A], scale_tril [..., A, A]) (continuous actions only).

        Args:
            x: ready MLP inputs [..., in_dim], or Inputs (encoded and concatenated by `join`).

        Returns:
            (mu [..., A], scale_tril [..., A, A]): the Gaussian's mean and Cholesky factor, its
            diagonal softplus(raw) + min_std. Meaningless for a discrete decoder.
        """
        out = self.raw(self.join(x))
        return out[..., :self.act_dim], self._tril(out)

    def _tril(self, out: torch.Tensor) -> torch.Tensor:
        a = self.act_dim
        tril = torch.diag_embed(self._std(out))
        if self.config.covariance == "full":
            tril = tril.clone()
            rows, cols = torch.tril_indices(a, a, offset=-1)
            tril[..., rows, cols] = out[..., 2 * a:]
        return tril

    def logits(self, x: torch.Tensor | Inputs) -> torch.Tensor:
        """x -> log pi over the discrete actions [..., n_actions] (normalised).

        Args:
            x: ready MLP inputs [..., in_dim], or Inputs (encoded and concatenated by `join`).

        Returns:
            [..., n_actions] log-probabilities (log_softmax of the raw outputs).
        """
        return torch.log_softmax(self.raw(self.join(x)), dim=-1)

    def log_prob_raw(self, out: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log pi(a | .) from raw outputs [..., n_out]: actions [..., A] or indices [...] -> [...].

        The diagonal Gaussian is torch.distributions.Normal's expression, term for term (the
        same bits and gradients), without building the distribution object.

        Args:
            out: [..., n_out] raw outputs (`raw`, `head`).
            action: [..., A] continuous actions, or [...] discrete indices.

        Returns:
            [...] log-density (continuous, summed over A) or log-probability (discrete), in nats.
        """
        if self.spec.discrete:
            logp = torch.log_softmax(out, dim=-1)
            return logp.gather(-1, action.long().unsqueeze(-1)).squeeze(-1)
        mu = out[..., :self.act_dim]
        if self.config.covariance == "diag":
            std = self._std(out)
            var = std ** 2
            density = -((action - mu) ** 2) / (2 * var) - std.log() - LOG_SQRT_2PI  # [..., A]
            if len(self.low):
                density = self._censored(density, mu, std, action)
            return density.sum(-1)
        return MultivariateNormal(mu, scale_tril=self._tril(out)).log_prob(action)

    def _censored(self, density: torch.Tensor, mu: torch.Tensor, std: torch.Tensor,
                  action: torch.Tensor) -> torch.Tensor:
        """Per dimension: log Phi((mu - high) / std) where the action is on its upper bound,
        log Phi((low - mu) / std) on its lower one, the density elsewhere  [..., A].
        """
        low, high = self.low.to(mu), self.high.to(mu)
        # a finite stand-in where a side is unbounded, so no branch carries inf into a gradient
        at_high = action >= high
        at_low = action <= low
        up = torch.special.log_ndtr((mu - torch.where(torch.isfinite(high), high, mu.detach())) / std)
        down = torch.special.log_ndtr((torch.where(torch.isfinite(low), low, mu.detach()) - mu) / std)
        return torch.where(at_high, up, torch.where(at_low, down, density))

    def log_prob_joined(self, x: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """log pi(a | x) for MLP inputs x [..., in_dim]: actions [..., A] or indices [...] -> [...].

        Args:
            x: [..., in_dim] MLP inputs.
            action: [..., A] continuous actions, or [...] discrete indices.

        Returns:
            [...] log pi(a | x) in nats.
        """
        return self.log_prob_raw(self.raw(x), action)

    def log_prob(self, x: torch.Tensor | Inputs, action: torch.Tensor) -> torch.Tensor:
        """log pi(a | o, g): the Gaussian density N(a; mu, Sigma), or the categorical's log
        probability of the action index.

        Args:
            x: ready MLP inputs [..., in_dim], or Inputs (encoded and concatenated by `join`).
            action: [..., A] continuous actions, or [...] discrete indices.

        Returns:
            [...] log pi(a | o, g) in nats.
        """
        return self.log_prob_joined(self.join(x), action)

    @torch.no_grad()
    def score_goals(self, obs: torch.Tensor, features: torch.Tensor | None, goals: torch.Tensor,
                    positions: torch.Tensor | None, actions: torch.Tensor,
                    candidates: torch.Tensor | None = None) -> torch.Tensor:
        """log pi(a_i | o_i, g) of every agent's candidate goals at each step, the first layer
        split (module docstring): obs [S, N, *obs_shape], features [S, N, F] or None, goals
        [S, K, G], positions [S, N, G] or None (absolute goals), actions [S, N, ...];
        candidates [S, N, C] goal indices (None: all K) -> [S, N, C] (or [S, N, K]). Equal to
        log_prob on the concatenated inputs up to float rounding.

        Args:
            obs: [S, N, *obs_shape] observations of S steps.
            features: [S, N, F] the vector beside them, or None.
            goals: [S, K, G] candidate goals G^t (absolute).
            positions: [S, N, G] agent positions, the origin of the relative goal input; None:
                the decoder reads absolute goals.
            actions: [S, N, A] continuous actions or [S, N] discrete indices.
            candidates: [S, N, C] long goal indices to score per agent-step; None: all K.

        Returns:
            [S, N, C] (or [S, N, K]) log pi(a_i^t | o_i^t, G^t_k), computed without gradients.
        """
        s, n = obs.shape[:2]
        own = self.encode(obs)  # [S, N, E]
        if features is not None:
            own = torch.cat([own, features], dim=-1)
        first = self._linears()[0]
        e = own.shape[-1]
        w_own, w_goal = first.weight[:, :e], first.weight[:, e:]  # [hidden, E], [hidden, G]
        hidden = first.bias.shape[0]
        obs_part = torch.addmm(first.bias, own.reshape(s * n, e), w_own.t())  # [S N, hidden]
        if positions is not None:
            obs_part = obs_part - positions.reshape(s * n, -1).to(obs_part.dtype) @ w_goal.t()
        obs_part = obs_part.view(s, n, 1, hidden)
        goal_part = (goals.reshape(-1, goals.shape[-1]) @ w_goal.t()).view(s, -1, hidden)  # [S, K, hidden]
        if candidates is None:
            pre = goal_part[:, None].expand(s, n, *goal_part.shape[1:]) + obs_part  # [S, N, K, hidden]
        else:
            steps = torch.arange(s, device=obs.device)[:, None, None]
            pre = goal_part[steps, candidates] + obs_part  # [S, N, C, hidden]
        c = pre.shape[2]
        out = self.head(pre.reshape(-1, hidden)).view(s, n, c, -1)
        act = actions[:, :, None].expand(s, n, c, *actions.shape[2:])
        return self.log_prob_raw(out, act)

    def mean_action(self, x: torch.Tensor | Inputs) -> torch.Tensor:
        """The deterministic action: the Gaussian's mean (clipped to the data's bounds, where it has
        them), or the most likely discrete action.

        Args:
            x: ready MLP inputs [..., in_dim], or Inputs (encoded and concatenated by `join`).

        Returns:
            [..., A] mean actions, or [...] long argmax indices for a discrete decoder.
        """
        out = self.raw(self.join(x))
        if self.spec.discrete:
            return out.argmax(-1)
        return self._clip(out[..., :self.act_dim])

    def _clip(self, mu: torch.Tensor) -> torch.Tensor:
        """Means [..., A] clipped to the data's bounds (unchanged where there are none)."""
        return torch.clamp(mu, self.low.to(mu), self.high.to(mu)) if len(self.low) else mu

    def mean_then_spread_loss(self, x: torch.Tensor | Inputs, action: torch.Tensor) -> torch.Tensor:
        """A per-row loss for continuous actions [..., A] -> [...]: the squared error of the
        (clipped) mean action plus -log pi(a) with the mean held fixed, so the mean is fitted as
        behaviour cloning fits it and the std by the likelihood given that mean.
        """
        out = self.raw(self.join(x))
        mu = out[..., :self.act_dim]
        held = torch.cat([mu.detach(), out[..., self.act_dim:]], dim=-1)
        return ((self._clip(mu) - action) ** 2).sum(-1) - self.log_prob_raw(held, action)

    @torch.no_grad()
    def act(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        """The deterministic policy (mean action) in the rollout signature (obs, goal) -> action,
        on lga's vector observations (an egocentric-image decoder renders its images from them).

        Args:
            obs: [B, N, D] lga env observations (converted to the model's device and dtype).
            goal: [B, N, 2] each agent's absolute goal.

        Returns:
            [B, N, 2] mean actions (unclipped; the env clips), without gradients.
        """
        p = next(self.parameters())
        obs, goal = obs.to(device=p.device, dtype=p.dtype), goal.to(device=p.device, dtype=p.dtype)
        if self.spec.render is not None:
            from lga.env.images import ImageView, render_observations

            images = render_observations(obs, ImageView(**self.spec.render))
            return self.mean_action(Inputs(images, obs[..., 0:2], goal - obs[..., 2:4]))
        return self.mean_action(policy_input(obs, goal))


Policy = GaussianPolicy  # the decoder for every kind of data; the name of its first, Gaussian form
