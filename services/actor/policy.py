"""Epsilon-greedy exploration over Q-maps, one observation or a batch of environments.

Following the paper, epsilon sets both the Gaussian noise added to the Q-map (std
``eps*noise_std_start + (1-eps)*noise_std_end``) and the probability of acting at a
uniformly random pixel (``eps*random_pixel_prob``); at ``eps == 0`` training still
adds the end noise. ``eps=None`` is the greedy policy of evaluation: the pure argmax,
drawing nothing from the generator. A batch may take one epsilon per observation:
with ``policy.novelty_eps`` only the steps whose conditioning goal holds a novel object
explore and the others act greedily (``novelty_exploration``).

An action is drawn in two parts, so that the network may run elsewhere with the same
result. ``draw`` takes everything random from the policy's generator, observation by
observation in order, before any network runs: the random-pixel coin, then either the
random pixel or a seed for the Q-map's noise. ``pick`` then takes the argmax of the Q-map
plus the noise that seed makes (float32, from its own generator). The network's part
(``Actions``) is the actor's own network (``NetworkActions``) or, with
``cluster.inference = "central"``, the inference role, which runs ``NetworkActions`` on the
learner's last published weights; the same draws on the same weights give the same pixels.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import torch

from common.config import PolicyConfig
from common.episode import HEIGHTMAP_SIZE, Observation
from common.goal_graph import AbstractState, GoalGraph
from common.model import QNetwork, load_weights
from common.wire import WeightsMessage
from services.actor.episode_loop import PolicyInput

Pixel = tuple[int, int]
Epsilon = float | None | Sequence[float | None]
"""One exploration rate for a whole batch, or one per observation (None: greedy)."""
MAP_SHAPE = (HEIGHTMAP_SIZE, HEIGHTMAP_SIZE)
"""The Q-map's shape: the heightmap's."""
SEED_BOUND = 2**63
"""Noise seeds are drawn from [0, SEED_BOUND), so that they travel as int64."""


def exploration(eps: float, config: PolicyConfig | None = None) -> tuple[float, float]:
    """(noise_std, random_pixel_prob) for exploration rate ``eps`` in [0, 1]."""
    if not 0.0 <= eps <= 1.0:
        raise ValueError(f"eps must be in [0, 1], got {eps}")
    cfg = config or PolicyConfig()
    noise_std = eps * cfg.noise_std_start + (1.0 - eps) * cfg.noise_std_end
    return noise_std, eps * cfg.random_pixel_prob


@dataclass(frozen=True)
class Draw:
    """What one action drew before the network: a random pixel, or the std and seed of the
    Gaussian noise its Q-map gets (std 0: the plain argmax)."""

    pixel: Pixel | None = None
    noise_std: float = 0.0
    noise_seed: int = 0


def draw(
    eps: float | None,
    rng: np.random.Generator,
    config: PolicyConfig | None = None,
    shape: tuple[int, int] = MAP_SHAPE,
) -> Draw:
    """The random part of one action on a Q-map of ``shape``: with the random-pixel
    probability a uniformly random pixel, else the noise's std and a seed; ``eps=None`` (the
    greedy policy) draws nothing."""
    if eps is None:
        return Draw()
    noise_std, random_prob = exploration(eps, config)
    if rng.random() < random_prob:
        return Draw(pixel=(int(rng.integers(shape[0])), int(rng.integers(shape[1]))))
    return Draw(noise_std=noise_std, noise_seed=int(rng.integers(SEED_BOUND)))


def pick(qmap: np.ndarray, drawn: Draw) -> Pixel:
    """The pixel (px, py) ``drawn`` picks on a (H, W) Q-map: its random pixel, else the
    argmax of the map plus the noise of its seed."""
    if qmap.ndim != 2:
        raise ValueError(f"qmap must be 2-D (H, W), got shape {qmap.shape}")
    if drawn.pixel is not None:
        return drawn.pixel
    q = qmap
    if drawn.noise_std > 0:
        noise = np.random.default_rng(drawn.noise_seed).standard_normal(q.shape, np.float32)
        q = q + np.float32(drawn.noise_std) * noise
    px, py = np.unravel_index(int(np.argmax(q)), q.shape)
    return int(px), int(py)


def novelty_exploration(
    graph: GoalGraph, inputs: Sequence[PolicyInput], eps: float
) -> list[float | None]:
    """Per-step exploration under ``policy.novelty_eps``: ``eps`` for a step whose
    conditioning goal (the subgoal, for subgoal-following methods) holds a novel object,
    greedy (None) for every other step."""
    return [eps if graph.is_novel(p.goal) else None for p in inputs]


class Actions(Protocol):
    """The network's part of a batch of actions, and the weights version it acts with."""

    @property
    def version(self) -> int: ...

    def pixels(self, inputs: Sequence[PolicyInput], draws: Sequence[Draw]) -> list[Pixel]: ...


class NetworkActions:
    """A Q-network's part of epsilon-greedy actions (no gradients): each observation's
    Q-map, and the pixel each draw picks on it.

    The model may be shared with a learner: it is moved to ``device`` but its train/eval
    mode is left alone (the network has no mode-dependent layers). Torch's thread count
    is a process setting and is left to the caller (actors use one).
    """

    def __init__(self, model: QNetwork, graph: GoalGraph, device: torch.device | None = None):
        if model.state_size != graph.state_size:
            raise ValueError(
                f"model state_size {model.state_size} != graph state_size {graph.state_size}"
            )
        self.device = device or torch.device("cpu")
        self.model = model.to(self.device)
        self.graph = graph
        self.version = -1
        """The weights version last loaded (-1: none)."""

    def load(self, weights: WeightsMessage) -> None:
        """Act with ``weights`` from now on (raises ValueError for tensors that do not fit)."""
        load_weights(self.model, weights.tensors)
        self.version = weights.version

    @torch.no_grad()
    def q_maps(
        self,
        observations: Sequence[Observation],
        states: Sequence[AbstractState],
        goals: Sequence[int],
    ) -> np.ndarray:
        """(N, 90, 90) float32 Q-maps of the head each observation's holding flag selects."""
        if not len(observations) == len(states) == len(goals) > 0:
            raise ValueError(
                f"need as many states ({len(states)}) and goals ({len(goals)}) "
                f"as observations ({len(observations)}), at least one"
            )
        dev = self.device
        heightmap = np.stack([np.asarray(o.heightmap, dtype=np.float32) for o in observations])
        in_hand = np.stack([np.asarray(o.in_hand, dtype=np.float32) for o in observations])
        state_goal = np.stack(
            [self.graph.encode_pair(s, g) for s, g in zip(states, goals, strict=True)]
        )
        holding = torch.tensor([bool(o.holding) for o in observations], device=dev)
        q = self.model(
            torch.from_numpy(heightmap).unsqueeze(1).to(dev),
            torch.from_numpy(in_hand).unsqueeze(1).to(dev),
            torch.from_numpy(state_goal).to(dev),
            holding,
        )
        return q.float().cpu().numpy()

    def pixels(self, inputs: Sequence[PolicyInput], draws: Sequence[Draw]) -> list[Pixel]:
        """The pixel each draw picks on its input's Q-map."""
        if len(draws) != len(inputs):
            raise ValueError(f"need one draw per input ({len(inputs)}), got {len(draws)}")
        maps = self.q_maps(
            [p.observation for p in inputs], [p.state for p in inputs], [p.goal for p in inputs]
        )
        return [pick(q, d) for q, d in zip(maps, draws, strict=True)]


class Policy:
    """Epsilon-greedy actions for several environments at once: the draws here, from the
    caller's generator; the rest from ``actions`` (see the module docstring)."""

    def __init__(self, actions: Actions, config: PolicyConfig | None = None) -> None:
        self.actions = actions
        self.config = config or PolicyConfig()

    @classmethod
    def of_network(
        cls,
        model: QNetwork,
        graph: GoalGraph,
        device: torch.device | None = None,
        config: PolicyConfig | None = None,
    ) -> Policy:
        """The policy of a Q-network in this process."""
        return cls(NetworkActions(model, graph, device), config)

    def act(
        self,
        observations: Sequence[Observation],
        states: Sequence[AbstractState],
        goals: Sequence[int],
        eps: Epsilon,
        rng: np.random.Generator,
    ) -> list[Pixel]:
        """One epsilon-greedy pixel per observation (state = current abstract state,
        goal = the structure index pursued); ``eps=None`` acts greedily, a sequence gives
        each observation its own rate."""
        inputs = [PolicyInput(*row) for row in zip(observations, states, goals, strict=True)]
        return self.choose(inputs, eps, rng)

    def choose(
        self, inputs: Sequence[PolicyInput], eps: Epsilon, rng: np.random.Generator
    ) -> list[Pixel]:
        """``act`` on the inputs of an episode loop (observation, state, conditioning goal):
        every draw first, then the network for the inputs left without a pixel."""
        rates = [eps] * len(inputs) if eps is None or isinstance(eps, float | int) else list(eps)
        if len(rates) != len(inputs):
            raise ValueError(f"need one eps per observation ({len(inputs)}), got {len(rates)}")
        draws = [
            draw(e, rng, self.config, np.shape(p.observation.heightmap))
            for p, e in zip(inputs, rates, strict=True)
        ]
        left = [i for i, d in enumerate(draws) if d.pixel is None]
        asked = [inputs[i] for i in left], [draws[i] for i in left]
        picked = iter(self.actions.pixels(*asked) if left else [])
        return [d.pixel if d.pixel is not None else next(picked) for d in draws]
