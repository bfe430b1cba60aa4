"""Episode replay: whole episodes in a bounded store, uniform sampling, goal labelling.

Sampling picks a stored episode uniformly, then one of its steps uniformly (the
paper's rule). The goal a step is trained towards and its reward come from the run's
method (``services.methods``: ``label``, e.g. the subgoal pursued at that step for
``ours``, a relabelled goal for ``her``; ``reward``, the paper's -1 per step and 0 on
reaching the label, or the shaped reward). A method with a meta-controller adds its
subgoal choices drawn from the batch's episodes (``Method.meta_batch``). Pure logic: no
threads, no I/O.
"""

from __future__ import annotations

import numpy as np

from common.batch import Batch
from common.episode import HEIGHTMAP_SIZE, Episode
from common.goal_graph import GoalGraph
from services.methods import Method
from services.methods.ours import Ours


class ReplayStore:
    """At most ``capacity`` episodes; adding beyond it evicts the oldest. Steps are labelled
    and rewarded by ``method`` (default: ours)."""

    def __init__(
        self,
        capacity: int,
        graph: GoalGraph,
        method: Method | None = None,
        seed: int = 0,
    ) -> None:
        if capacity < 1:
            raise ValueError(f"replay capacity must be >= 1 episode, got {capacity}")
        self.capacity = capacity
        self.graph = graph
        self.method = method or Ours(graph)
        self.rng = np.random.default_rng(seed)
        self._episodes: list[Episode] = []
        self._next = 0  # slot the next episode overwrites once full
        self._steps = np.zeros(capacity, dtype=np.int64)
        self.num_steps = 0
        """Steps (transitions) currently stored."""

    def __len__(self) -> int:
        return len(self._episodes)

    def check(self, episode: Episode) -> None:
        """Raise ValueError naming the first value of ``episode`` the store would refuse:
        every value later used as an index or a pixel (structures, subgoals and the end
        goal inside the graph, action pixels inside the heightmap; dtypes, shapes and bools
        are checked by ``Episode.validate`` and the wire)."""
        episode.validate()
        if episode.num_steps < 1:
            raise ValueError("episode has no steps: nothing to learn from")
        for name in ("structures", "subgoals"):
            values = getattr(episode, name)
            if values.min() < 0 or values.max() >= len(self.graph):
                raise ValueError(f"episode field {name!r} holds a structure outside the graph")
        if not 0 <= episode.end_goal < len(self.graph):
            raise ValueError(f"episode end_goal {episode.end_goal} is outside the graph")
        actions = episode.actions
        if actions.min() < 0 or actions.max() >= HEIGHTMAP_SIZE:
            raise ValueError(
                f"episode actions hold a pixel outside 0..{HEIGHTMAP_SIZE - 1} "
                f"(range {actions.min()}..{actions.max()})"
            )
        self.method.check(episode)

    def add(self, episode: Episode) -> None:
        """Store an episode (``check``ed first), evicting the oldest when full."""
        self.check(episode)
        slot = self._next
        if len(self._episodes) < self.capacity:
            self._episodes.append(episode)
        else:
            self.num_steps -= int(self._steps[slot])
            self._episodes[slot] = episode
        self._steps[slot] = episode.num_steps
        self.num_steps += episode.num_steps
        self._next = (slot + 1) % self.capacity

    def episodes(self) -> list[Episode]:
        """Stored episodes, oldest first."""
        if len(self._episodes) < self.capacity:
            return list(self._episodes)
        return self._episodes[self._next :] + self._episodes[: self._next]

    def can_sample(self, learning_starts: int) -> bool:
        """True once at least ``learning_starts`` steps (and at least one) are stored."""
        return self.num_steps >= max(1, learning_starts)

    def sample_indices(self, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """(slots, steps): an episode uniformly, then one of its steps uniformly."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        if not self._episodes:
            raise ValueError("cannot sample from an empty replay store")
        slots = self.rng.integers(len(self._episodes), size=batch_size)
        steps = (self.rng.random(batch_size) * self._steps[slots]).astype(np.int64)
        return slots, steps

    def sample(self, batch_size: int) -> Batch:
        """A batch of uniformly sampled, labelled transitions."""
        return self._batch(*self.sample_indices(batch_size))

    def _batch(self, slots: np.ndarray, steps: np.ndarray) -> Batch:
        picked = [self._episodes[s] for s in slots]
        labels = np.array(
            [self.method.label(e, int(t), self.rng) for e, t in zip(picked, steps, strict=True)]
        )

        def obs(field: str) -> tuple[np.ndarray, np.ndarray]:
            """Step ``t`` and ``t + 1`` of ``field`` for every pick: one gather of pairs."""
            both = np.stack(
                [getattr(e, field)[t : t + 2] for e, t in zip(picked, steps, strict=True)]
            )
            return both[:, 0], both[:, 1]

        def pairs(t_of: np.ndarray) -> np.ndarray:
            structures = np.array([e.structures[t] for e, t in zip(picked, t_of, strict=True)])
            flags = np.array([e.flags[t] for e, t in zip(picked, t_of, strict=True)])
            return self.graph.encode_pairs(structures, flags, labels)

        nxt = steps + 1
        rewards = [
            self.method.reward(e, int(t), int(g))
            for e, t, g in zip(picked, steps, labels, strict=True)
        ]
        heightmap, next_heightmap = obs("heightmaps")
        in_hand, next_in_hand = obs("in_hands")
        holding, next_holding = obs("holding")
        actions = np.stack([e.actions[t] for e, t in zip(picked, steps, strict=True)])
        return Batch(
            heightmap=np.ascontiguousarray(heightmap),
            in_hand=np.ascontiguousarray(in_hand),
            holding=holding.copy(),
            state_goal=pairs(steps),
            action=actions.astype(np.int64),
            reward=np.array([r for r, _ in rewards], dtype=np.float32),
            done=np.array([d for _, d in rewards], dtype=np.bool_),
            next_heightmap=np.ascontiguousarray(next_heightmap),
            next_in_hand=np.ascontiguousarray(next_in_hand),
            next_holding=next_holding.copy(),
            next_state_goal=pairs(nxt),
            meta=self.method.meta_batch(picked, self.rng),
        )
