"""Epsilon-greedy exploration over Q-maps, one observation or a batch of environments.

Following the paper, epsilon sets both the Gaussian noise added to the Q-map (std
``eps*noise_std_start + (1-eps)*noise_std_end``) and the probability of acting at a
uniformly random pixel (``eps*random_pixel_prob``); at ``eps == 0`` training still
adds the end noise. ``eps=None`` is the greedy policy of evaluation: the pure argmax,
drawing nothing from the generator. A batch may take one epsilon per observation:
with ``policy.novelty_eps`` only the steps whose conditioning goal holds a novel object
explore and the others act greedily (``novelty_exploration``).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from common.config import PolicyConfig
from common.episode import Observation
from common.goal_graph import AbstractState, GoalGraph
from common.model import QNetwork
from services.actor.episode_loop import PolicyInput

Pixel = tuple[int, int]
Epsilon = float | None | Sequence[float | None]
"""One exploration rate for a whole batch, or one per observation (None: greedy)."""


def exploration(eps: float, config: PolicyConfig | None = None) -> tuple[float, float]:
    """(noise_std, random_pixel_prob) for exploration rate ``eps`` in [0, 1]."""
    if not 0.0 <= eps <= 1.0:
        raise ValueError(f"eps must be in [0, 1], got {eps}")
    cfg = config or PolicyConfig()
    noise_std = eps * cfg.noise_std_start + (1.0 - eps) * cfg.noise_std_end
    return noise_std, eps * cfg.random_pixel_prob


def select_action(
    qmap: np.ndarray | torch.Tensor,
    eps: float | None,
    rng: np.random.Generator,
    config: PolicyConfig | None = None,
) -> Pixel:
    """Pixel (px, py) of a (H, W) Q-map: a uniformly random pixel with the random-pixel
    probability, else the argmax of the Q-map plus Gaussian noise. Training keeps the
    end noise (``noise_std_end``) at eps == 0 as the paper does; ``eps=None`` is the
    greedy policy of evaluation (pure argmax, draws nothing)."""
    q = qmap.detach().cpu().numpy() if isinstance(qmap, torch.Tensor) else np.asarray(qmap)
    if q.ndim != 2:
        raise ValueError(f"qmap must be 2-D (H, W), got shape {q.shape}")
    if eps is not None:
        noise_std, random_prob = exploration(eps, config)
        if rng.random() < random_prob:
            return int(rng.integers(q.shape[0])), int(rng.integers(q.shape[1]))
        q = q + rng.normal(0.0, noise_std, size=q.shape)
    px, py = np.unravel_index(int(np.argmax(q)), q.shape)
    return int(px), int(py)


def novelty_exploration(
    graph: GoalGraph, inputs: Sequence[PolicyInput], eps: float
) -> list[float | None]:
    """Per-step exploration under ``policy.novelty_eps``: ``eps`` for a step whose
    conditioning goal (the subgoal, for subgoal-following methods) holds a novel object,
    greedy (None) for every other step."""
    return [eps if graph.is_novel(p.goal) else None for p in inputs]


class Policy:
    """A Q-network acting for several environments at once (no gradients).

    The model may be shared with a learner: it is moved to ``device`` but its train/eval
    mode is left alone (the network has no mode-dependent layers). Torch's thread count
    is a process setting and is left to the caller (actors use one).
    """

    def __init__(
        self,
        model: QNetwork,
        graph: GoalGraph,
        device: torch.device | None = None,
        config: PolicyConfig | None = None,
    ) -> None:
        if model.state_size != graph.state_size:
            raise ValueError(
                f"model state_size {model.state_size} != graph state_size {graph.state_size}"
            )
        self.device = device or torch.device("cpu")
        self.model = model.to(self.device)
        self.graph = graph
        self.config = config or PolicyConfig()

    @torch.no_grad()
    def q_maps(
        self,
        observations: Sequence[Observation],
        states: Sequence[AbstractState],
        goals: Sequence[int],
    ) -> np.ndarray:
        """(N, 90, 90) Q-maps of the head each observation's holding flag selects."""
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
        return q.cpu().numpy()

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
        maps = self.q_maps(observations, states, goals)
        rates = [eps] * len(maps) if eps is None or isinstance(eps, float | int) else list(eps)
        if len(rates) != len(maps):
            raise ValueError(f"need one eps per observation ({len(maps)}), got {len(rates)}")
        return [select_action(q, e, rng, self.config) for q, e in zip(maps, rates, strict=True)]

    def choose(
        self, inputs: Sequence[PolicyInput], eps: Epsilon, rng: np.random.Generator
    ) -> list[Pixel]:
        """``act`` on the inputs of an episode loop (observation, state, conditioning goal)."""
        return self.act(
            [p.observation for p in inputs],
            [p.state for p in inputs],
            [p.goal for p in inputs],
            eps,
            rng,
        )
