"""The goal graph: qualitative block structures and the one-block edges between them.

A structure is a stack of layers on the platform, bottom to top, written as the
layer names joined by commas, e.g. ``c_c,_b_,_r_``; the empty platform is ``___``.
Layer alphabet of the paper: ``c__`` (one cube, left), ``__c`` (one cube, right),
``c_c`` (two cubes), ``_b_`` (brick), ``_r_`` (roof). Edges add exactly one block:
an empty layer gets a single-block layer, a single cube layer becomes ``c_c``. A
new layer may only start on a buildable top (``_b_``, ``c_c``) and only below the
height limit; a roof ends a stack.

Novel objects (the reference's transfer alphabet), each named by a letter:

- ``t``, the small roof, pairs like a cube: ``t__``, ``__t``, ``t_t``. Nothing stands
  on a layer holding a small roof, so ``t_t`` is an end goal at any height (as a roof
  is) and ``t__`` is never one (it is completed to ``t_t`` first).
- ``y``, the cylinder, pairs like a cube and ``y_y`` is buildable: the next layer
  stands on it as on ``c_c`` (the abstraction applies the cube-pair rules to it).

Indices are stable: index 0 is the root, then structures sorted by height, then
by their layers compared in alphabet order (``c__ < __c < c_c < _b_ < _r_``, a novel
object's layers after them). An extended graph keeps every index of the graph it
extends: it adds one novel object at a time, always in the order ``t`` then ``y``,
appending the structures each one brings in that sort order. So the graph with
``t,y`` keeps every index of the graph with ``t``, which keeps the base graph's.

An abstract state is a structure index plus a clutter flag (set when the
platform holds anything the alphabet cannot describe); its encoding is a one-hot
vector over all structures followed by the flag bit.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cache, cached_property
from typing import NamedTuple

import numpy as np

EMPTY_NAME = "___"
MAX_HEIGHT = 5


class StructureError(ValueError):
    """A structure name that is malformed or cannot be built."""


@dataclass(frozen=True)
class LayerType:
    """One symbol of the layer alphabet.

    ``blocks`` is how many blocks the layer holds, ``block`` their kind,
    ``buildable`` whether a new layer may start on it, ``terminal`` whether it
    ends a stack, ``completes`` the single-block layers it is reached from,
    ``canonical`` False for layers the goals never use (a right cube alone).
    A complete terminal layer is an end goal at any height.
    """

    name: str
    block: str
    blocks: int
    buildable: bool = False
    terminal: bool = False
    completes: tuple[str, ...] = ()
    canonical: bool = True

    @property
    def complete(self) -> bool:
        """True when no block can be added to this layer."""
        return self.blocks == 2 or self.block not in PAIRED_BLOCKS


PAIRED_BLOCKS = frozenset({"cube", "cylinder", "small_roof"})

BASE_LAYERS: tuple[LayerType, ...] = (
    LayerType("c__", "cube", 1),
    LayerType("__c", "cube", 1, canonical=False),
    LayerType("c_c", "cube", 2, buildable=True, completes=("c__", "__c")),
    LayerType("_b_", "brick", 1, buildable=True),
    LayerType("_r_", "roof", 1, terminal=True),
)
NOVEL_OBJECTS: dict[str, tuple[LayerType, ...]] = {
    "t": (
        LayerType("t__", "small_roof", 1, terminal=True),
        LayerType("__t", "small_roof", 1, terminal=True, canonical=False),
        LayerType("t_t", "small_roof", 2, terminal=True, completes=("t__", "__t")),
    ),
    "y": (
        LayerType("y__", "cylinder", 1),
        LayerType("__y", "cylinder", 1, canonical=False),
        LayerType("y_y", "cylinder", 2, buildable=True, completes=("y__", "__y")),
    ),
}
"""The novel objects by letter, in the order an extension adds them."""
_BASE_NAMES = frozenset(layer.name for layer in BASE_LAYERS)


def parse_objects(objects: str | Iterable[str]) -> tuple[str, ...]:
    """Novel object letters from ``"t,y"`` (or an iterable of letters), in extension order;
    raises ValueError naming an unknown letter."""
    items = objects.split(",") if isinstance(objects, str) else list(objects)
    letters = {item.strip() for item in items} - {""}
    unknown = sorted(letters - NOVEL_OBJECTS.keys())
    if unknown:
        known = ", ".join(f"{k} ({v[0].block})" for k, v in NOVEL_OBJECTS.items())
        raise ValueError(f"unknown novel object {unknown[0]!r} (known: {known})")
    return tuple(k for k in NOVEL_OBJECTS if k in letters)


Structure = tuple[str, ...]


class AbstractState(NamedTuple):
    """A node of the goal graph plus the clutter flag."""

    structure: int
    flag: bool = False


class GoalGraph:
    """All structures up to ``max_height`` layers over a layer alphabet, with their edges."""

    def __init__(
        self,
        max_height: int = MAX_HEIGHT,
        layers: Sequence[LayerType] = BASE_LAYERS,
        _base: GoalGraph | None = None,
    ) -> None:
        if max_height < 1:
            raise ValueError(f"max_height must be >= 1, got {max_height}")
        names = [layer.name for layer in layers]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate layer names in alphabet: {names}")
        self.max_height = max_height
        self.layers: dict[str, LayerType] = {layer.name: layer for layer in layers}
        self._order = {name: i for i, name in enumerate(names)}
        found = self._enumerate()
        if _base is not None:
            missing = set(_base.structures) - set(found)
            if missing:
                raise ValueError(f"extension drops structures of its base: {sorted(missing)[:3]}")
            base_set = set(_base.structures)
            new = sorted((s for s in found if s not in base_set), key=self._sort_key)
            self.structures: tuple[Structure, ...] = _base.structures + tuple(new)
        else:
            self.structures = tuple(sorted(found, key=self._sort_key))
        self._index = {s: i for i, s in enumerate(self.structures)}
        self._children: list[list[int]] = [[] for _ in self.structures]
        for s in self.structures:
            for child in self._successors(s):
                self._children[self._index[s]].append(self._index[child])
        for kids in self._children:
            kids.sort()

    # -- construction -------------------------------------------------------------------------
    def _sort_key(self, s: Structure) -> tuple[int, tuple[int, ...]]:
        return (len(s), tuple(self._order[name] for name in s))

    def _successors(self, s: Structure) -> list[Structure]:
        out: list[Structure] = []
        top = self.layers[s[-1]] if s else None
        if top is not None:
            for layer in self.layers.values():
                if top.name in layer.completes:
                    out.append(s[:-1] + (layer.name,))
        if len(s) < self.max_height and (top is None or top.buildable):
            for layer in self.layers.values():
                if layer.blocks == 1:
                    out.append(s + (layer.name,))
        return out

    def _enumerate(self) -> set[Structure]:
        seen: set[Structure] = {()}
        frontier: list[Structure] = [()]
        while frontier:
            nxt: list[Structure] = []
            for s in frontier:
                for child in self._successors(s):
                    if child not in seen:
                        seen.add(child)
                        nxt.append(child)
            frontier = nxt
        return seen

    def extended(self, objects: str | Iterable[str] = tuple(NOVEL_OBJECTS)) -> GoalGraph:
        """This graph plus the novel ``objects`` (letters, e.g. ``"t,y"``; all by default),
        added one at a time in ``NOVEL_OBJECTS`` order; every existing index keeps its
        meaning. Objects the graph already has are skipped."""
        graph = self
        for letter in parse_objects(objects):
            if letter not in graph.objects:
                layers = tuple(graph.layers.values()) + NOVEL_OBJECTS[letter]
                graph = GoalGraph(graph.max_height, layers, _base=graph)
        return graph

    @property
    def objects(self) -> tuple[str, ...]:
        """The novel objects in this graph's alphabet, by letter."""
        return tuple(k for k, v in NOVEL_OBJECTS.items() if v[0].name in self.layers)

    # -- names --------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.structures)

    @property
    def root(self) -> int:
        """Index of the empty platform."""
        return 0

    def name(self, index: int) -> str:
        """Readable name of a structure, e.g. ``c_c,_b_,_r_``."""
        s = self.structures[index]
        return ",".join(s) if s else EMPTY_NAME

    def index(self, name_or_structure: str | Structure) -> int:
        """Index of a structure given by name or layer tuple; raises StructureError."""
        s = (
            self.parse(name_or_structure)
            if isinstance(name_or_structure, str)
            else tuple(name_or_structure)
        )
        try:
            return self._index[s]
        except KeyError:
            raise StructureError(f"{','.join(s)!r} is not a structure of this graph") from None

    def parse(self, name: str) -> Structure:
        """Parse ``c_c,_b_,_r_`` into layers, explaining why a name is not a structure."""
        text = name.strip()
        if text in ("", EMPTY_NAME, "empty"):
            return ()
        tokens = [t.strip() for t in text.split(",")]
        for pos, token in enumerate(tokens):
            if token == "":
                raise StructureError(f"{name!r}: layer {pos + 1} is empty (stray comma?)")
            if token not in self.layers:
                known = ", ".join(self.layers)
                novel = next(
                    (k for k, v in NOVEL_OBJECTS.items() if token in {x.name for x in v}), ""
                )
                hint = f"; {token!r} needs the novel object {novel!r}" if novel else ""
                raise StructureError(
                    f"{name!r}: unknown layer {token!r} at position {pos + 1}"
                    f" (known layers: {known}{hint})"
                )
        if len(tokens) > self.max_height:
            raise StructureError(
                f"{name!r}: {len(tokens)} layers exceed the height limit of {self.max_height}"
            )
        for pos, token in enumerate(tokens[:-1]):
            below = self.layers[token]
            if below.terminal:
                raise StructureError(
                    f"{name!r}: nothing can stand on {token!r} (layer {pos + 1} ends the stack)"
                )
            if not below.buildable:
                raise StructureError(
                    f"{name!r}: layer {pos + 2} cannot start on {token!r}, which is not buildable"
                )
        return tuple(tokens)

    # -- structure facts ----------------------------------------------------------------------
    def height(self, index: int) -> int:
        """Number of layers."""
        return len(self.structures[index])

    def num_blocks(self, index: int) -> int:
        """Number of blocks, which is also the length of every path from the root."""
        return sum(self.layers[name].blocks for name in self.structures[index])

    def block_kinds(self, index: int) -> list[str]:
        """Block kinds needed to build a structure, bottom layer first."""
        out: list[str] = []
        for name in self.structures[index]:
            layer = self.layers[name]
            out.extend([layer.block] * layer.blocks)
        return out

    @cached_property
    def height_table(self) -> np.ndarray:
        """int64 (N,): each structure's number of layers (``height``)."""
        return np.array([len(s) for s in self.structures], dtype=np.int64)

    def state_label(self, state: AbstractState) -> str:
        """A state's structure name, with ``(flagged)`` when its flag is set."""
        return self.name(state.structure) + (" (flagged)" if state.flag else "")

    def children(self, index: int) -> list[int]:
        """Structures reached by adding one block."""
        return list(self._children[index])

    @cached_property
    def edges(self) -> tuple[tuple[int, int], ...]:
        """All one-block edges as (from, to) index pairs."""
        return tuple((i, j) for i, kids in enumerate(self._children) for j in kids)

    def is_goal(self, index: int) -> bool:
        """A goal is any non-root structure built left-cube-first."""
        s = self.structures[index]
        return bool(s) and all(self.layers[name].canonical for name in s)

    def is_novel(self, index: int) -> bool:
        """True when the structure holds a novel object."""
        return any(name not in _BASE_NAMES for name in self.structures[index])

    def is_end_goal(self, index: int, max_height: int | None = None) -> bool:
        """End goal of Λ_h: a goal with a complete top that is full-height or terminal
        (a roof, two small roofs)."""
        h = self.max_height if max_height is None else max_height
        s = self.structures[index]
        if not self.is_goal(index) or len(s) > h:
            return False
        top = self.layers[s[-1]]
        return top.complete and (top.terminal or len(s) == h)

    def goals(self, max_height: int | None = None) -> list[int]:
        """All goals up to a height, in index order."""
        h = self.max_height if max_height is None else max_height
        return [i for i in range(len(self)) if self.is_goal(i) and self.height(i) <= h]

    def end_goals(self, max_height: int | None = None) -> list[int]:
        """The support of Λ_h (uniform), in index order."""
        h = self.max_height if max_height is None else max_height
        self._check_height(h)
        return [i for i in range(len(self)) if self.is_end_goal(i, h)]

    def _check_height(self, h: int) -> None:
        if not 1 <= h <= self.max_height:
            raise ValueError(f"max height must be in 1..{self.max_height}, got {h}")

    def correct_blocks(self, state: int, goal: int) -> int:
        """Blocks of ``goal`` already in place in ``state`` (layers compared bottom up)."""
        count = 0
        for have, want in zip(self.structures[state], self.structures[goal], strict=False):
            if have == want:
                count += self.layers[want].blocks
                continue
            if have in self.layers[want].completes:
                count += 1
            break
        return count

    def progress(self, state: AbstractState, goal: int) -> float:
        """Fraction of the goal's blocks correctly placed; 0 when the platform is cluttered."""
        if state.flag:
            return 0.0
        return self.correct_blocks(state.structure, goal) / max(1, self.num_blocks(goal))

    # -- encodings ----------------------------------------------------------------------------
    @property
    def state_size(self) -> int:
        """Length of one abstract-state encoding: one-hot over structures plus the flag."""
        return len(self) + 1

    def encode_state(self, state: AbstractState) -> np.ndarray:
        """One-hot + flag encoding of an abstract state (float32)."""
        out = np.zeros(self.state_size, dtype=np.float32)
        out[state.structure] = 1.0
        out[-1] = float(state.flag)
        return out

    def decode_state(self, vector: np.ndarray) -> AbstractState:
        """Inverse of ``encode_state``; raises ValueError on a vector that is not one."""
        v = np.asarray(vector)
        if v.shape != (self.state_size,):
            raise ValueError(f"state vector must have shape ({self.state_size},), got {v.shape}")
        hot = np.flatnonzero(v[:-1] == 1)
        if len(hot) != 1 or np.count_nonzero(v[:-1]) != 1 or v[-1] not in (0, 1):
            raise ValueError("state vector is not a one-hot structure plus a 0/1 flag")
        return AbstractState(int(hot[0]), bool(v[-1]))

    def encode_pair(self, state: AbstractState, goal: AbstractState | int) -> np.ndarray:
        """Network input: current state encoding followed by the goal encoding."""
        g = goal if isinstance(goal, AbstractState) else AbstractState(goal, False)
        return np.concatenate([self.encode_state(state), self.encode_state(g)])

    def encode_pairs(
        self, structures: np.ndarray, flags: np.ndarray, goals: np.ndarray
    ) -> np.ndarray:
        """``encode_pair`` of many (state, goal structure) pairs at once: (N, 2 * state_size)
        float32 rows for the states ``structures[i]``, ``flags[i]`` and the goals
        ``goals[i]`` (flag clear)."""
        rows = np.arange(len(structures))
        out = np.zeros((len(structures), 2 * self.state_size), dtype=np.float32)
        out[rows, structures] = 1.0
        out[:, self.state_size - 1] = flags
        out[rows, self.state_size + np.asarray(goals)] = 1.0
        return out

    def decode_pair(self, vector: np.ndarray) -> tuple[AbstractState, AbstractState]:
        """Inverse of ``encode_pair``."""
        v = np.asarray(vector)
        if v.shape != (2 * self.state_size,):
            raise ValueError(f"pair vector must have shape ({2 * self.state_size},), got {v.shape}")
        return self.decode_state(v[: self.state_size]), self.decode_state(v[self.state_size :])


def default_graph() -> GoalGraph:
    """The paper's graph: base alphabet, five layers."""
    return _DEFAULT


def novel_graph(objects: str | Iterable[str] = tuple(NOVEL_OBJECTS)) -> GoalGraph:
    """The paper's graph extended with novel ``objects`` (e.g. ``"t,y"``), built once per set;
    raises ValueError naming an unknown letter."""
    return _extended(parse_objects(objects))


@cache
def _extended(letters: tuple[str, ...]) -> GoalGraph:
    return _DEFAULT.extended(letters)


_DEFAULT = GoalGraph()
