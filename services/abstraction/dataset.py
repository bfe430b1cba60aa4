"""Pairs of (side-view depth image, abstract state) on disk: chunked ``.npz`` files and a manifest.

A data folder holds ``manifest.json`` and chunks ``pairs-00000.npz``, ... Each chunk is a
numpy archive (written with ``savez_compressed``, read with ``allow_pickle=False``) of six
arrays with one row per pair:

- ``images``: uint8 (n, 72, 72), the side view quantised over 0..``IMAGE_MAX_M`` metres
  (0.47 mm a level); with ``cross_view`` (n, 2, 72, 72), the side view then the cross view
  (``heightmap.cross_view``, the side view turned a right angle), both over the same range
- ``structures``: int16 (n,), the structure index of the privileged abstraction
- ``flags``: bool (n,), its clutter flag
- ``scenes``: int32 (n,), the scene (one scripted build or agent episode) the pair comes from
- ``margins``: float32 (n,), the reading's distance in metres from a rule's boundary
  (``Reading.margin_m``; inf when no test ran)
- ``rules``: int8 (n,), the rule that margin comes from, an index into
  ``services.blocks.abstraction.RULES`` (``Reading.margin_rule``; -1 when no test ran)

The manifest records the counts, the graph (novel objects and number of structures), the
image size, dtype, range and views, and the collection's settings (``cross_view`` absent:
false). ``scene_end`` is one past the largest scene id, which is ``scenes`` unless ids were
skipped (a tall scene that recorded nothing; absent in folders from before it: ``scenes``).
A manifest whose ``depth_bits`` is not 8 (16-bit depth, a retired option) is refused. One
collected with the retired ``distinct_frames`` (a frame that repeated its scene's previous
one skipped) reads as any other: its pairs are those frames, with their scene ids.
Reading checks the manifest, then every chunk's member names and array headers (dtype,
shape, size) before any array data is read, then the value ranges; anything else is
refused with a message naming the file.
"""

from __future__ import annotations

import json
import re
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from common.atomic_file import atomic_write
from common.episode import quantize
from common.goal_graph import AbstractState, GoalGraph, novel_graph
from services.blocks.abstraction import RULES, rule_index
from services.blocks.heightmap import SIDE_FAR, SIDE_SIZE, checked_supersample

FORMAT = 3
KIND = "gspl-abstraction-pairs"
MANIFEST = "manifest.json"
IMAGE_SIZE = SIDE_SIZE
IMAGE_MAX_M = SIDE_FAR
MAX_MANIFEST_BYTES = 1 << 20
_CHUNK_NAME = re.compile(r"pairs-\d{5}\.npz")
_FIELDS: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "images": (np.dtype(np.uint8), (IMAGE_SIZE, IMAGE_SIZE)),
    "structures": (np.dtype(np.int16), ()),
    "flags": (np.dtype(np.bool_), ()),
    "scenes": (np.dtype(np.int32), ()),
    "margins": (np.dtype(np.float32), ()),
    "rules": (np.dtype(np.int8), ()),
}


def check_depth_bits(record: dict[str, Any]) -> None:
    """ValueError unless a manifest's images (or a classifier's training data, from its
    checkpoint meta) have 8-bit depth, the one format: ``depth_bits`` 8 or absent."""
    bits = record.get("depth_bits", 8)
    if type(bits) is not int or bits != 8:
        raise ValueError(f"depth_bits {bits!r}: only 8-bit depth is read (16 bits is retired)")


def has_cross_view(record: dict[str, Any]) -> bool:
    """Whether a manifest's pairs (or a classifier's training data, from its checkpoint meta)
    hold the cross view beside the side view: false when the record predates the setting;
    ValueError unless a bool."""
    cross = record.get("cross_view", False)
    if not isinstance(cross, bool):
        raise ValueError(f"cross_view must be a bool, got {cross!r}")
    return cross


def image_views(record: dict[str, Any]) -> int:
    """How many views each stored image of the record's data holds: 1, or 2 with the cross
    view."""
    return 1 + has_cross_view(record)


def image_shape(views: int) -> tuple[int, ...]:
    """One stored image's shape: (72, 72) for the side view alone, (views, 72, 72) else."""
    if type(views) is not int or views not in (1, 2):
        raise ValueError(f"views must be 1 or 2, got {views!r}")
    return (IMAGE_SIZE, IMAGE_SIZE) if views == 1 else (views, IMAGE_SIZE, IMAGE_SIZE)


def image_record(views: int = 1) -> dict[str, Any]:
    """The manifest's ``image`` entry for ``views`` views."""
    record = {"size": IMAGE_SIZE, "dtype": "uint8", "min_m": 0.0, "max_m": IMAGE_MAX_M}
    return record if views == 1 else {**record, "views": views}


def _fields(views: int) -> dict[str, tuple[np.dtype, tuple[int, ...]]]:
    """The chunk arrays' (dtype, trailing shape) for images of ``views`` views."""
    return {**_FIELDS, "images": (np.dtype(np.uint8), image_shape(views))}


class DataError(ValueError):
    """A data folder, manifest or chunk that is not what this format writes."""


@dataclass
class Pairs:
    """Pairs in memory, one row each (see the module docstring for dtypes)."""

    images: np.ndarray
    structures: np.ndarray
    flags: np.ndarray
    scenes: np.ndarray
    margins: np.ndarray
    rules: np.ndarray

    def __len__(self) -> int:
        return len(self.structures)

    @property
    def views(self) -> int:
        """Views each image holds: 1 for (n, 72, 72) images, 2 for (n, 2, 72, 72)."""
        return 1 if self.images.ndim == 3 else self.images.shape[1]

    def take(self, rows: np.ndarray) -> Pairs:
        """The pairs at ``rows`` (indices or a boolean mask)."""
        return Pairs(*(getattr(self, f)[rows] for f in _FIELDS))

    @staticmethod
    def concat(parts: Iterable[Pairs]) -> Pairs:
        """The pairs of ``parts`` in order."""
        parts = list(parts)
        if not parts:
            return Pairs(*(np.zeros((0, *shape), dtype=dtype) for dtype, shape in _FIELDS.values()))
        return Pairs(*(np.concatenate([getattr(p, f) for p in parts]) for f in _FIELDS))


def graph_name(graph: GoalGraph) -> str:
    """``paper`` or ``paper+t,y``: the paper's graph and its novel objects."""
    return "paper" + (f"+{','.join(graph.objects)}" if graph.objects else "")


def write_chunk(path: Path, pairs: Pairs, views: int = 1) -> None:
    """Write ``pairs`` (images of ``views`` views) as one chunk file (atomically)."""
    arrays = {}
    for name, (dtype, shape) in _fields(views).items():
        arr = np.ascontiguousarray(getattr(pairs, name))
        if arr.dtype != dtype or arr.shape != (len(pairs), *shape):
            raise ValueError(
                f"{name} must be {dtype} {(len(pairs), *shape)}, got {arr.dtype} {arr.shape}"
            )
        arrays[name] = arr
    atomic_write(path, lambda f: np.savez_compressed(f, **arrays))


def _check_member(zf: zipfile.ZipFile, path: Path, name: str, rows: int, views: int) -> None:
    """Refuse a member whose header is not (dtype, shape) of ``rows`` pairs (images of
    ``views`` views), or whose size is not what that header implies, before its data is
    read."""
    dtype, trailing = _fields(views)[name]
    want_shape = (rows, *trailing)
    info = zf.getinfo(f"{name}.npy")
    with zf.open(info) as f:
        try:
            version = np.lib.format.read_magic(f)
            if version == (1, 0):
                shape, fortran, got = np.lib.format.read_array_header_1_0(f)
            elif version == (2, 0):
                shape, fortran, got = np.lib.format.read_array_header_2_0(f)
            else:
                raise ValueError(f"npy version {version}")
        except ValueError as exc:
            raise DataError(f"{path}: {name} is not a plain numpy array ({exc})") from None
        header = f.tell()
    if got != dtype or shape != want_shape or fortran:
        raise DataError(
            f"{path}: {name} is {got} {shape}, expected {dtype} {want_shape} (from the manifest)"
        )
    if info.file_size != header + dtype.itemsize * int(np.prod(want_shape)):
        raise DataError(f"{path}: {name} holds {info.file_size} bytes, not what its header says")


def read_chunk(path: Path, rows: int, num_structures: int, views: int = 1) -> Pairs:
    """One chunk of ``rows`` pairs over a graph of ``num_structures`` structures, its images
    of ``views`` views, checked."""
    fields = tuple(_FIELDS)
    try:
        with zipfile.ZipFile(path) as zf:
            members = sorted(zf.namelist())
            want = sorted(f"{name}.npy" for name in fields)
            if members != want:
                raise DataError(f"{path}: holds {members}, expected {want}")
            for name in fields:
                _check_member(zf, path, name, rows, views)
    except (zipfile.BadZipFile, OSError) as exc:
        raise DataError(f"{path}: not a readable chunk ({exc})") from None
    with np.load(path, allow_pickle=False) as npz:
        pairs = Pairs(**{name: npz[name] for name in fields})
    if rows and not (pairs.structures.min() >= 0 and pairs.structures.max() < num_structures):
        raise DataError(f"{path}: structures outside 0..{num_structures - 1}")
    if rows and pairs.scenes.min() < 0:
        raise DataError(f"{path}: negative scene ids")
    if rows and not (pairs.margins >= 0).all():
        raise DataError(f"{path}: margins must be >= 0")
    if rows and not (pairs.rules.min() >= -1 and pairs.rules.max() < len(RULES)):
        raise DataError(f"{path}: rules outside -1..{len(RULES) - 1}")
    return pairs


def write_manifest(folder: Path, manifest: dict[str, Any]) -> None:
    """Write ``manifest.json`` (atomically)."""
    text = json.dumps(manifest, indent=2) + "\n"
    atomic_write(folder / MANIFEST, lambda f: f.write(text.encode()))


def new_manifest(graph: GoalGraph, settings: dict[str, Any]) -> dict[str, Any]:
    """An empty manifest for pairs over ``graph``, recording the collection ``settings``
    (as JSON gives them back: tuples become lists)."""
    return {
        "kind": KIND,
        "format": FORMAT,
        "graph": graph_name(graph),
        "objects": ",".join(graph.objects),
        "structures": len(graph),
        "image": image_record(image_views(settings)),
        **json.loads(json.dumps(settings)),
        "pairs": 0,
        "scenes": 0,
        "flagged": 0,
        "chunks": [],
    }


def read_manifest(folder: Path) -> tuple[dict[str, Any], GoalGraph]:
    """The manifest of a data folder and its graph; DataError for anything unexpected."""
    path = Path(folder) / MANIFEST
    if not path.is_file():
        raise DataError(f"{folder}: no {MANIFEST} (not a data folder)")
    if path.stat().st_size > MAX_MANIFEST_BYTES:
        raise DataError(f"{path}: larger than {MAX_MANIFEST_BYTES} bytes")
    try:
        m = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise DataError(f"{path}: not JSON ({exc})") from None
    if not isinstance(m, dict) or m.get("kind") != KIND or m.get("format") != FORMAT:
        raise DataError(f"{path}: not a {KIND} manifest of format {FORMAT}")
    try:
        check_depth_bits(m)
        want_image = image_record(image_views(m))
    except ValueError as exc:
        raise DataError(f"{path}: {exc}") from None
    if m.get("image") != want_image:
        raise DataError(f"{path}: image {m.get('image')!r}, expected {want_image!r}")
    try:
        graph = novel_graph(m["objects"])
    except (KeyError, TypeError, ValueError) as exc:
        raise DataError(f"{path}: bad objects ({exc})") from None
    if m.get("structures") != len(graph):
        raise DataError(f"{path}: {m.get('structures')!r} structures, the graph has {len(graph)}")
    chunks = m.get("chunks")
    if not isinstance(chunks, list):
        raise DataError(f"{path}: chunks must be a list")
    for c in chunks:
        ok = isinstance(c, dict) and isinstance(c.get("file"), str) and type(c.get("pairs")) is int
        if not ok or not _CHUNK_NAME.fullmatch(c["file"]) or c["pairs"] < 0:
            raise DataError(f"{path}: bad chunk entry {c!r}")
    if m.get("pairs") != sum(c["pairs"] for c in chunks):
        raise DataError(f"{path}: pairs {m.get('pairs')!r} is not the sum over its chunks")
    try:
        side_supersample(m)
    except ValueError as exc:
        raise DataError(f"{path}: {exc}") from None
    return m, graph


def side_supersample(record: dict[str, Any]) -> int:
    """Rays per side-view pixel side that a manifest's images (or a classifier's training
    data, from its checkpoint meta) were rendered with: 1 when the record predates the
    setting, which had one ray per pixel; ValueError unless an integer in range."""
    return checked_supersample(record.get("side_supersample", 1))


def load_pairs(folder: Path) -> tuple[Pairs, dict[str, Any], GoalGraph]:
    """Every pair of a data folder, with its manifest and graph, all checked."""
    folder = Path(folder)
    manifest, graph = read_manifest(folder)
    parts = [
        read_chunk(folder / c["file"], c["pairs"], len(graph), image_views(manifest))
        for c in manifest["chunks"]
    ]
    pairs = Pairs.concat(parts)
    _check_scene_end(folder, manifest, int(pairs.scenes.max(initial=-1)))
    return pairs, manifest, graph


SCENE_END_KEY = "scene_end"
"""Manifest field: one past the largest scene id (absent in folders from before it)."""


def scene_end(record: dict[str, Any]) -> Any:
    """A manifest's or data record's first scene id beyond its scenes: ``scene_end``, or
    the scene count in one from before ids could skip."""
    return record.get(SCENE_END_KEY, record.get("scenes"))


def _check_scene_end(folder: Path, manifest: dict[str, Any], last: int) -> None:
    """DataError unless the manifest's ``scene_end`` is one past the last scene id, or,
    in a folder from before it, every id is below the scene count."""
    if SCENE_END_KEY not in manifest:
        scenes = manifest.get("scenes")
        if type(scenes) is not int or last >= scenes:
            raise DataError(f"{folder}: scene id {last} with {scenes!r} scenes")
        return
    end = manifest[SCENE_END_KEY]
    if type(end) is not int:
        raise DataError(f"{folder}: scene_end {end!r} is not an integer")
    if last >= 0 and end != last + 1:
        raise DataError(f"{folder}: scene_end {end} is not one past the last scene id {last}")


class ChunkWriter:
    """Appends pairs to a data folder, one chunk file per ``chunk`` pairs; the manifest is
    rewritten after every chunk, so a stopped collection leaves a readable folder."""

    def __init__(
        self, folder: Path, graph: GoalGraph, chunk: int, settings: dict[str, Any]
    ) -> None:
        if chunk < 1:
            raise ValueError(f"chunk must be >= 1, got {chunk}")
        self.folder, self.graph, self.chunk = Path(folder), graph, chunk
        if (self.folder / MANIFEST).exists():
            raise FileExistsError(f"{self.folder} already holds a data set ({MANIFEST})")
        self.folder.mkdir(parents=True, exist_ok=True)
        self.manifest = new_manifest(graph, settings)
        self.views = image_views(settings)
        self._rows: list[tuple[np.ndarray, AbstractState, int, float, int]] = []
        self._scenes: set[int] = set()

    def add(
        self,
        image_m: np.ndarray,
        state: AbstractState,
        scene: int,
        margin_m: float,
        margin_rule: str = "",
    ) -> None:
        """One pair: a side view in metres (with the cross view, both stacked; quantised here
        to 8 bits), its state, scene id, the reading's margin from a rule boundary in metres
        and that rule (one of ``RULES``, "" when no test ran)."""
        if np.shape(image_m) != image_shape(self.views):
            raise ValueError(
                f"image must be {image_shape(self.views)} for {self.views} view(s), got"
                f" {np.shape(image_m)}"
            )
        image = quantize(image_m, IMAGE_MAX_M)
        self._rows.append((image, state, scene, margin_m, rule_index(margin_rule)))
        self._scenes.add(scene)
        if len(self._rows) >= self.chunk:
            self.flush()

    def flush(self) -> None:
        """Write the pending pairs as a chunk and update the manifest."""
        if not self._rows:
            return
        n = len(self._rows)
        pairs = Pairs(
            np.stack([r[0] for r in self._rows]),
            np.array([r[1].structure for r in self._rows], dtype=np.int16),
            np.array([r[1].flag for r in self._rows], dtype=np.bool_),
            np.array([r[2] for r in self._rows], dtype=np.int32),
            np.array([r[3] for r in self._rows], dtype=np.float32),
            np.array([r[4] for r in self._rows], dtype=np.int8),
        )
        m = self.manifest
        name = f"pairs-{len(m['chunks']):05d}.npz"
        write_chunk(self.folder / name, pairs, self.views)
        m["chunks"].append({"file": name, "pairs": n})
        m["pairs"] += n
        m["flagged"] += int(pairs.flags.sum())
        m["scenes"] = len(self._scenes)
        m[SCENE_END_KEY] = max(self._scenes) + 1
        write_manifest(self.folder, m)
        self._rows.clear()
