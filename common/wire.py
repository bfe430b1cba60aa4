"""Wire format: versioned msgpack messages with lz4-compressed numpy arrays.

Every message is one msgpack map ``{"v": WIRE_VERSION, "kind": <str>, <field>: <value>, ...}``
holding exactly the fields of its dataclass. Values are msgpack ints (signed 64-bit), floats,
bools, strs of at most ``MAX_STR_LEN`` characters, maps of at most ``MAX_MAP_ENTRIES``
entries with such strs as keys, nested maps for nested records (the ``episode`` of an
EpisodeMessage), and arrays as ``{"dtype": <name>, "shape": [<int>, ...], "data": <bin>}``
where ``data`` is the C-order little-endian raw bytes compressed as one lz4 block without a
stored size. The decoder derives the uncompressed size from dtype and shape and refuses it before
decompressing when the message's arrays together would exceed ``max_bytes``, so a forged
shape cannot make it allocate more than the bound. Only the dtypes in ``DTYPES`` travel;
nothing is ever pickled.

Compression: lz4 block in its default mode (acceleration 1), each array one block, so an
episode's image stack compresses as a whole and consecutive frames share matches. Measured with
``gspl bench wire`` (synthetic 90x90 block scenes, 10-step episodes, one thread, under load):
about 0.3 KB per transition on the wire (31x smaller than raw); 110,000 to 190,000
transitions/s encoded and 80,000 to 130,000 decoded (the lower figures once the data set
outgrows the CPU caches). Fast mode (acceleration 4..16) is no faster or smaller on these
images; high-compression mode shrinks the images 2.2x (level 4) to 3.7x (level 9) but encodes
10x to 17x slower. Default mode meets both targets (>= 20,000 transitions/s, <= 3 KB) with
margin while keeping the actor's encode cost lowest, so it is the one used.

Every malformed input to ``decode`` raises ``WireError`` naming what is wrong; encode raises it
too for a message whose fields do not fit the schema.
"""

from __future__ import annotations

import dataclasses
import math
import operator
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, get_args, get_type_hints

import lz4.block
import msgpack
import numpy as np

from common.episode import (
    HEIGHTMAP_SIZE,
    IN_HAND_MAX_M,
    IN_HAND_SIZE,
    Episode,
    episode_array_bytes,
)

if TYPE_CHECKING:
    import torch

WIRE_VERSION = 2
DEFAULT_MAX_BYTES = 64 * 1024 * 1024
MAX_NDIM = 8
MAX_STR_LEN = 256
"""Longest str field or map key a message may carry (reasons, names)."""
MAX_MAP_ENTRIES = 4096
"""Most entries a map field may hold (tensors by name, counts by goal, batch arrays)."""
_MESSAGE_SLACK = 4096
"""Bytes a message may take beyond its arrays and their names: field names, counters."""
_INT_MIN = -(2**63)
_INT_MAX = 2**63 - 1

DTYPES: dict[str, np.dtype] = {
    name: np.dtype(name).newbyteorder("<")
    for name in ("uint8", "bool", "int16", "int32", "int64", "float16", "float32", "float64")
}
"""Wire dtype names and their little-endian numpy dtypes: the only dtypes that travel."""
_WIRE_NAME: dict[np.dtype, str] = {np.dtype(name): name for name in DTYPES}
_WEIGHT_DTYPES = (np.dtype(np.float32), np.dtype(np.float16))


class WireError(ValueError):
    """A message that cannot be encoded or decoded; the text names what is wrong."""


def _check_non_negative(msg: object, *names: str) -> None:
    for name in names:
        if getattr(msg, name) < 0:
            raise ValueError(f"{name} must be >= 0, got {getattr(msg, name)}")


def _check_counts(name: str, counts: Mapping[str, int]) -> None:
    for key, value in counts.items():
        if value < 0:
            raise ValueError(f"{name}[{key!r}] must be >= 0, got {value}")


@dataclass(frozen=True, eq=False)
class EpisodeMessage:
    """A finished episode (or chunk) from an actor, tagged with where and how it was made."""

    KIND: ClassVar[str] = "episode"

    episode: Episode
    actor_id: int
    policy_version: int
    seed: int
    actor_env_steps: int
    episode_index: int
    progress: float
    """Fraction of the end goal's blocks placed correctly at the end (0..1)."""
    heightmap_max_m: float
    """The range the heightmaps are stored over (``model.heightmap_max_m``)."""

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent field."""
        self.episode.validate()
        _check_non_negative(self, "actor_id", "policy_version", "actor_env_steps", "episode_index")
        if not (math.isfinite(self.progress) and 0.0 <= self.progress <= 1.0):
            raise ValueError(f"progress must be in [0, 1], got {self.progress}")
        if not (math.isfinite(self.heightmap_max_m) and self.heightmap_max_m > 0.0):
            raise ValueError(f"heightmap_max_m must be > 0, got {self.heightmap_max_m}")


INSERT_STATUSES = ("stored", "duplicate", "rate_limited", "busy", "finished")
"""What replay says of one insert: stored; already stored (a resend); refused for now
(limiter, full queue: send again after ``retry_after_s``); refused for good (the run's
env-step budget is spent)."""


@dataclass(frozen=True)
class InsertReply:
    """Replay's answer to an EpisodeMessage, with the run's env steps inserted so far."""

    KIND: ClassVar[str] = "insert_reply"

    status: str
    env_steps: int
    episodes: int
    retry_after_s: float

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent field."""
        if self.status not in INSERT_STATUSES:
            raise ValueError(f"status must be one of {INSERT_STATUSES}, got {self.status!r}")
        _check_non_negative(self, "env_steps", "episodes")
        if not (math.isfinite(self.retry_after_s) and self.retry_after_s >= 0):
            raise ValueError(f"retry_after_s must be finite and >= 0, got {self.retry_after_s}")


REFUSAL_REASONS = (
    "malformed",
    "bad_request",
    "not_ready",
    "rate_limited",
    "busy",
    "finished",
    "internal",
)
"""Why a query got no data: it could not be decoded or validated (counted, dropped); it
asked for too much; replay holds too few steps, the learner is ahead of the ratio, a
queue is full (ask again later); the run's budget is spent; a failure on the serving
side (for an insert: send the episode again)."""


MAX_REFUSAL_BYTES = 4096
"""Largest encoded Refusal a peer reads (a reason and a one-line detail)."""


@dataclass(frozen=True)
class Refusal:
    """The error reply of any queryable: a reason from ``REFUSAL_REASONS`` and a detail."""

    KIND: ClassVar[str] = "refusal"

    reason: str
    detail: str

    @classmethod
    def of(cls, reason: str, detail: str = "") -> Refusal:
        """A refusal whose detail is cut to ``MAX_STR_LEN`` characters."""
        return cls(reason, detail[:MAX_STR_LEN])

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent field."""
        if self.reason not in REFUSAL_REASONS:
            raise ValueError(f"reason must be one of {REFUSAL_REASONS}, got {self.reason!r}")


@dataclass(frozen=True)
class RunStatus:
    """Replay's run totals (counted from every inserted episode) and fill, for the learner's
    run record and dashboards. ``recent_success``/``recent_progress`` are means over the
    last episodes, -1 before any."""

    KIND: ClassVar[str] = "run_status"

    env_steps: int
    episodes: int
    stored_episodes: int
    stored_steps: int
    sampled: int
    finished: bool
    recent_success: float
    recent_progress: float
    goal_attempts: dict[str, int]
    goal_successes: dict[str, int]
    subgoal_attempts: dict[str, int]
    subgoal_successes: dict[str, int]

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent field."""
        _check_non_negative(
            self, "env_steps", "episodes", "stored_episodes", "stored_steps", "sampled"
        )
        for name in ("goal_attempts", "goal_successes", "subgoal_attempts", "subgoal_successes"):
            _check_counts(name, getattr(self, name))
        for name in ("recent_success", "recent_progress"):
            value = getattr(self, name)
            if not (value == -1.0 or 0.0 <= value <= 1.0):
                raise ValueError(f"{name} must be -1 or in [0, 1], got {value}")


@dataclass(frozen=True, eq=False)
class WeightsMessage:
    """Network weights as named float32 or float16 tensors, with the learner's counters."""

    KIND: ClassVar[str] = "weights"

    version: int
    updates: int
    tensors: dict[str, np.ndarray]

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent field."""
        _check_non_negative(self, "version", "updates")
        for name, arr in self.tensors.items():
            if arr.dtype not in _WEIGHT_DTYPES:
                raise ValueError(f"tensors[{name!r}] has dtype {arr.dtype}, expected float32/16")

    @classmethod
    def from_state_dict(
        cls,
        state_dict: Mapping[str, torch.Tensor],
        version: int,
        updates: int,
        half: bool = False,
    ) -> WeightsMessage:
        """Copy a torch state_dict (floating-point tensors only) into a message, in float16 if
        ``half``, else float32."""
        import torch

        dtype = torch.float16 if half else torch.float32
        tensors: dict[str, np.ndarray] = {}
        for name, tensor in state_dict.items():
            if not isinstance(tensor, torch.Tensor):
                raise WireError(f"tensors[{name!r}]: not a torch.Tensor")
            if not tensor.is_floating_point():
                raise WireError(f"tensors[{name!r}]: dtype {tensor.dtype} is not floating point")
            tensors[name] = tensor.detach().to(device="cpu", dtype=dtype, copy=True).numpy()
        return cls(version=version, updates=updates, tensors=tensors)

    def to_state_dict(self) -> dict[str, torch.Tensor]:
        """The tensors as a torch state_dict (copies, in the message's dtype)."""
        import torch

        return {name: torch.tensor(arr) for name, arr in self.tensors.items()}


@dataclass(frozen=True)
class StatsMessage:
    """An actor's periodic stats record; goal counts are keyed by goal name."""

    KIND: ClassVar[str] = "stats"

    actor_id: int
    policy_version: int
    env_steps: int
    episodes: int
    steps_per_s: float
    wall_time: float
    goal_attempts: dict[str, int]
    goal_successes: dict[str, int]

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent field."""
        _check_non_negative(self, "actor_id", "policy_version", "env_steps", "episodes")
        if not (math.isfinite(self.steps_per_s) and self.steps_per_s >= 0):
            raise ValueError(f"steps_per_s must be finite and >= 0, got {self.steps_per_s}")
        if not math.isfinite(self.wall_time):
            raise ValueError(f"wall_time must be finite, got {self.wall_time}")
        _check_counts("goal_attempts", self.goal_attempts)
        _check_counts("goal_successes", self.goal_successes)


@dataclass(frozen=True)
class SampleRequest:
    """The learner asks replay for one batch, saying how far it has trained: its update count
    and its incarnation (hex; "" when it has none), so replay's rate limiter can follow a
    learner restored from an older checkpoint."""

    KIND: ClassVar[str] = "sample_request"

    request_id: int
    batch_size: int
    learner_updates: int = 0
    learner_incarnation: str = ""

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent field."""
        _check_non_negative(self, "request_id")
        _check_non_negative(self, "learner_updates")
        if self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {self.batch_size}")
        inc = self.learner_incarnation
        if inc and (len(inc) != 32 or any(c not in "0123456789abcdef" for c in inc)):
            raise ValueError(f"learner_incarnation must be 32 lowercase hex digits, got {inc!r}")


@dataclass(frozen=True, eq=False)
class SampleBatch:
    """Replay's answer to a SampleRequest: named arrays of one batch."""

    KIND: ClassVar[str] = "sample_batch"

    request_id: int
    arrays: dict[str, np.ndarray]

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent field."""
        _check_non_negative(self, "request_id")


ACT_ARRAYS: dict[str, tuple[np.dtype, tuple[int, ...]]] = {
    "heightmaps": (np.dtype(np.float32), (HEIGHTMAP_SIZE, HEIGHTMAP_SIZE)),
    "in_hands": (np.dtype(np.float32), (IN_HAND_SIZE, IN_HAND_SIZE)),
    "holding": (np.dtype(np.bool_), ()),
    "structures": (np.dtype(np.int16), ()),
    "flags": (np.dtype(np.bool_), ()),
    "goals": (np.dtype(np.int16), ()),
    "noise_std": (np.dtype(np.float64), ()),
    "noise_seeds": (np.dtype(np.int64), ()),
}
"""The arrays of an ActRequest: dtype and shape per observation."""


def _check_rows(msg: object, arrays: Mapping[str, tuple[np.dtype, tuple[int, ...]]]) -> int:
    """The row count the named arrays of ``msg`` share; ValueError naming the first array of
    the wrong dtype or shape."""
    rows = getattr(msg, next(iter(arrays))).shape[:1]
    for name, (dtype, trailing) in arrays.items():
        arr = getattr(msg, name)
        if arr.dtype != dtype:
            raise ValueError(f"{name} has dtype {arr.dtype}, expected {dtype}")
        if arr.shape != (*rows, *trailing):
            raise ValueError(f"{name} has shape {arr.shape}, expected {(*rows, *trailing)}")
    if not rows or rows[0] < 1:
        raise ValueError("needs at least one observation")
    return rows[0]


@dataclass(frozen=True, eq=False)
class ActRequest:
    """An actor asks the inference role for the pixels of a batch of observations: each
    observation's images in metres, holding flag, abstract state and conditioning goal, and
    what its epsilon-greedy draw left to the network (the std and seed of its Q-map noise;
    std 0: the plain argmax)."""

    KIND: ClassVar[str] = "act_request"

    request_id: int
    heightmaps: np.ndarray
    in_hands: np.ndarray
    holding: np.ndarray
    structures: np.ndarray
    flags: np.ndarray
    goals: np.ndarray
    noise_std: np.ndarray
    noise_seeds: np.ndarray

    @property
    def size(self) -> int:
        """The number of observations."""
        return int(self.holding.shape[0])

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent field: dtypes and shapes, images
        finite and in range (heightmaps >= 0, in-hand images in 0..IN_HAND_MAX_M), indices,
        stds and seeds >= 0. The graph's index bounds are the inference role's to check."""
        _check_non_negative(self, "request_id")
        _check_rows(self, ACT_ARRAYS)
        if not (np.isfinite(self.heightmaps).all() and (self.heightmaps >= 0).all()):
            raise ValueError("heightmaps must be finite and >= 0")
        in_hands = self.in_hands
        if not (
            np.isfinite(in_hands).all() and ((in_hands >= 0) & (in_hands <= IN_HAND_MAX_M)).all()
        ):
            raise ValueError(f"in_hands must be finite and in [0, {IN_HAND_MAX_M}]")
        for name in ("structures", "goals", "noise_seeds"):
            if (getattr(self, name) < 0).any():
                raise ValueError(f"{name} must be >= 0")
        if not (np.isfinite(self.noise_std).all() and (self.noise_std >= 0).all()):
            raise ValueError("noise_std must be finite and >= 0")


@dataclass(frozen=True, eq=False)
class ActReply:
    """The inference role's answer to an ActRequest: one pixel (x, y) per observation, and
    the weights version and learner incarnation (hex) that chose them."""

    KIND: ClassVar[str] = "act_reply"

    request_id: int
    policy_version: int
    incarnation: str
    pixels: np.ndarray

    def validate(self) -> None:
        """Raise ValueError naming the first inconsistent field."""
        _check_non_negative(self, "request_id", "policy_version")
        inc = self.incarnation
        if len(inc) != 32 or any(c not in "0123456789abcdef" for c in inc):
            raise ValueError(f"incarnation must be 32 lowercase hex digits, got {inc!r}")
        _check_rows(self, {"pixels": (np.dtype(np.int16), (2,))})
        if ((self.pixels < 0) | (self.pixels >= HEIGHTMAP_SIZE)).any():
            raise ValueError(f"pixels must be in [0, {HEIGHTMAP_SIZE})")


Message = (
    EpisodeMessage
    | WeightsMessage
    | StatsMessage
    | SampleRequest
    | SampleBatch
    | InsertReply
    | RunStatus
    | Refusal
    | ActRequest
    | ActReply
)
MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.KIND: cls
    for cls in (
        EpisodeMessage,
        WeightsMessage,
        StatsMessage,
        SampleRequest,
        SampleBatch,
        InsertReply,
        RunStatus,
        Refusal,
        ActRequest,
        ActReply,
    )
}
"""Message classes by their ``kind``."""
_MESSAGE_CLASSES = frozenset(MESSAGE_TYPES.values())


def _schema(cls: type) -> tuple[tuple[str, Any], ...]:
    hints = get_type_hints(cls)
    return tuple((f.name, hints[f.name]) for f in dataclasses.fields(cls))


_SCHEMAS: dict[type, tuple[tuple[str, Any], ...]] = {
    cls: _schema(cls) for cls in (Episode, *MESSAGE_TYPES.values())
}


def _short(value: Any) -> str:
    """A repr cut to a readable length, for error messages about hostile input."""
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


# ---------------------------------------------------------------- encoding


def _check_map_size(entries: int, path: str) -> None:
    if entries > MAX_MAP_ENTRIES:
        raise WireError(f"{path}: map of {entries} entries, at most {MAX_MAP_ENTRIES}")


def _check_map_key(key: Any, path: str) -> None:
    if not isinstance(key, str):
        raise WireError(f"{path}: key {_short(key)} is not a str")
    if len(key) > MAX_STR_LEN:
        raise WireError(f"{path}: key of {len(key)} characters, at most {MAX_STR_LEN}")


def episode_message_bytes(steps: int) -> int:
    """The most bytes an encoded EpisodeMessage of at most ``steps`` actions takes: its
    arrays in lz4's worst case (incompressible data) and the rest of the message."""
    raw = episode_array_bytes(steps)
    return raw + raw // 255 + 16 * len(Episode.FIELDS) + _MESSAGE_SLACK


def weights_message_bytes(shapes: Mapping[str, tuple[int, ...]]) -> int:
    """The most bytes an encoded WeightsMessage of tensors of these names and shapes takes:
    float32 arrays in lz4's worst case, their names and headers, and the counters."""
    total = _MESSAGE_SLACK
    for shape in shapes.values():
        raw = 4 * math.prod(shape)
        total += raw + raw // 255 + 16 + 4 * MAX_STR_LEN
    return total


def act_request_bytes(observations: int) -> int:
    """The most bytes an encoded ActRequest of ``observations`` takes (lz4's worst case)."""
    raw = observations * sum(
        dtype.itemsize * math.prod(trailing) for dtype, trailing in ACT_ARRAYS.values()
    )
    return raw + raw // 255 + 16 * len(ACT_ARRAYS) + _MESSAGE_SLACK


def act_reply_bytes(observations: int) -> int:
    """The most bytes an encoded ActReply of ``observations`` takes (lz4's worst case)."""
    raw = 4 * observations
    return raw + raw // 255 + 16 + _MESSAGE_SLACK


def _encode_array(value: Any, path: str) -> dict[str, Any]:
    if not isinstance(value, np.ndarray):
        raise WireError(f"{path}: expected a numpy array, got {type(value).__name__}")
    name = _WIRE_NAME.get(value.dtype.newbyteorder("="))
    if name is None:
        raise WireError(f"{path}: dtype {value.dtype} is not allowed on the wire")
    if value.ndim > MAX_NDIM:
        raise WireError(f"{path}: {value.ndim} dimensions, at most {MAX_NDIM}")
    raw = np.ascontiguousarray(value, dtype=DTYPES[name])
    data = lz4.block.compress(raw.data, store_size=False)
    return {"dtype": name, "shape": list(value.shape), "data": data}


def _encode_value(tp: Any, value: Any, path: str) -> Any:
    if tp is bool:
        if not isinstance(value, bool | np.bool_):
            raise WireError(f"{path}: expected a bool, got {type(value).__name__}")
        return bool(value)
    if tp is str:
        if not isinstance(value, str):
            raise WireError(f"{path}: expected a str, got {type(value).__name__}")
        if len(value) > MAX_STR_LEN:
            raise WireError(f"{path}: str of {len(value)} characters, at most {MAX_STR_LEN}")
        return value
    if tp is int:
        if isinstance(value, bool | np.bool_):
            raise WireError(f"{path}: expected an int, got bool")
        try:
            number = operator.index(value)
        except TypeError:
            raise WireError(f"{path}: expected an int, got {type(value).__name__}") from None
        if not _INT_MIN <= number <= _INT_MAX:
            raise WireError(f"{path}: int {number} outside the signed 64-bit range")
        return number
    if tp is float:
        if isinstance(value, bool | np.bool_) or not isinstance(
            value, int | float | np.integer | np.floating
        ):
            raise WireError(f"{path}: expected a float, got {type(value).__name__}")
        return float(value)
    if tp is np.ndarray:
        return _encode_array(value, path)
    if tp in _SCHEMAS:
        if not isinstance(value, tp):
            raise WireError(f"{path}: expected {tp.__name__}, got {type(value).__name__}")
        return _encode_fields(tp, value, path)
    # dict[str, V]
    value_tp = get_args(tp)[1]
    if not isinstance(value, Mapping):
        raise WireError(f"{path}: expected a dict, got {type(value).__name__}")
    _check_map_size(len(value), path)
    out = {}
    for key, item in value.items():
        _check_map_key(key, path)
        out[key] = _encode_value(value_tp, item, f"{path}[{key!r}]")
    return out


def _encode_fields(cls: type, obj: Any, path: str) -> dict[str, Any]:
    return {
        name: _encode_value(tp, getattr(obj, name), _join(path, name)) for name, tp in _SCHEMAS[cls]
    }


def encode(msg: Message) -> bytes:
    """Serialize a message; raise WireError if a field does not fit the schema."""
    cls = type(msg)
    if cls not in _MESSAGE_CLASSES:
        raise WireError(f"cannot encode {cls.__name__}: not a message type")
    body = {"v": WIRE_VERSION, "kind": cls.KIND}
    body.update(_encode_fields(cls, msg, ""))
    try:
        msg.validate()
    except ValueError as exc:
        raise WireError(f"invalid {cls.KIND} message: {exc}") from None
    return msgpack.packb(body, use_bin_type=True)


# ---------------------------------------------------------------- decoding


class _Budget:
    """Bytes of array data a message may still decompress to."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.left = limit

    def take(self, nbytes: int, path: str) -> None:
        if nbytes > self.left:
            raise WireError(
                f"{path}: {nbytes} bytes of array data exceed what is left of the "
                f"{self.limit}-byte bound ({self.left})"
            )
        self.left -= nbytes


def _check_keys(raw: dict[Any, Any], expected: set[str] | frozenset[str], path: str) -> None:
    missing = sorted(k for k in expected if k not in raw)
    if missing:
        raise WireError(f"missing field {_join(path, missing[0])!r}")
    extra = sorted(_short(k) for k in raw if k not in expected)
    if extra:
        raise WireError(f"unexpected field {extra[0]} in {path or 'message'}")


_ARRAY_KEYS = frozenset({"dtype", "shape", "data"})


def _decode_array(raw: Any, path: str, budget: _Budget) -> np.ndarray:
    if not isinstance(raw, dict):
        raise WireError(f"{path}: expected an array map, got {type(raw).__name__}")
    _check_keys(raw, _ARRAY_KEYS, path)
    name, shape, data = raw["dtype"], raw["shape"], raw["data"]
    if not isinstance(name, str) or name not in DTYPES:
        raise WireError(f"{path}: dtype {_short(name)} is not allowed on the wire")
    if not isinstance(shape, list) or len(shape) > MAX_NDIM:
        raise WireError(f"{path}: shape must be a list of at most {MAX_NDIM} ints")
    dtype = DTYPES[name]
    nbytes = dtype.itemsize
    for dim in shape:
        if type(dim) is not int or not 0 <= dim <= budget.limit:
            raise WireError(f"{path}: bad dimension {_short(dim)} in shape {_short(shape)}")
        nbytes *= dim
    budget.take(nbytes, path)
    if not isinstance(data, bytes):
        raise WireError(f"{path}: data must be bin, got {type(data).__name__}")
    try:
        out = lz4.block.decompress(data, uncompressed_size=nbytes, return_bytearray=True)
    except lz4.block.LZ4BlockError as exc:
        raise WireError(f"{path}: lz4 data is corrupt or larger than its shape: {exc}") from None
    if len(out) != nbytes:
        raise WireError(f"{path}: data holds {len(out)} bytes, shape {shape} needs {nbytes}")
    arr = np.frombuffer(out, dtype=dtype).reshape(shape)
    if name == "bool" and nbytes and np.frombuffer(out, dtype=np.uint8).max() > 1:
        raise WireError(f"{path}: bool array holds bytes other than 0 and 1")
    return arr


def _decode_value(tp: Any, raw: Any, path: str, budget: _Budget) -> Any:
    if tp is bool:
        if type(raw) is not bool:
            raise WireError(f"{path}: expected a bool, got {type(raw).__name__}")
        return raw
    if tp is str:
        if type(raw) is not str or len(raw) > MAX_STR_LEN:
            raise WireError(f"{path}: expected a str of at most {MAX_STR_LEN} characters")
        return raw
    if tp is int:
        if type(raw) is not int or not _INT_MIN <= raw <= _INT_MAX:
            raise WireError(f"{path}: expected a signed 64-bit int, got {type(raw).__name__}")
        return raw
    if tp is float:
        if type(raw) is not float:
            raise WireError(f"{path}: expected a float, got {type(raw).__name__}")
        return raw
    if tp is np.ndarray:
        return _decode_array(raw, path, budget)
    if tp in _SCHEMAS:
        if not isinstance(raw, dict):
            raise WireError(f"{path}: expected a map, got {type(raw).__name__}")
        _check_keys(raw, {name for name, _ in _SCHEMAS[tp]}, path)
        return tp(**_decode_fields(tp, raw, path, budget))
    # dict[str, V]
    value_tp = get_args(tp)[1]
    if not isinstance(raw, dict):
        raise WireError(f"{path}: expected a map, got {type(raw).__name__}")
    _check_map_size(len(raw), path)
    out = {}
    for key, item in raw.items():
        _check_map_key(key, path)
        out[key] = _decode_value(value_tp, item, f"{path}[{_short(key)}]", budget)
    return out


def _decode_fields(cls: type, raw: dict[str, Any], path: str, budget: _Budget) -> dict[str, Any]:
    return {
        name: _decode_value(tp, raw[name], _join(path, name), budget) for name, tp in _SCHEMAS[cls]
    }


def _unpack(data: bytes, max_bytes: int) -> Any:
    try:
        return msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            # Coarse bounds, above the schema's so that the decoder names the field past them.
            max_str_len=4 * MAX_STR_LEN,  # UTF-8 bytes of MAX_STR_LEN characters
            max_bin_len=max_bytes,
            max_array_len=8 * MAX_NDIM,  # arrays travel only as shapes
            max_map_len=2 * MAX_MAP_ENTRIES,
            max_ext_len=0,
        )
    except Exception as exc:  # msgpack raises several types for hostile input
        raise WireError(f"not a valid msgpack document: {type(exc).__name__}: {exc}") from None


def decode(
    data: bytes, max_bytes: int = DEFAULT_MAX_BYTES, expect: type[Message] | None = None
) -> Message:
    """Parse and validate one message; raise WireError for any malformed input.

    ``max_bytes`` bounds both the encoded size and the total decompressed array size;
    ``expect`` (a message class) rejects any other kind.
    """
    if expect is not None and expect not in _MESSAGE_CLASSES:
        raise TypeError(f"expect must be a message class, got {expect!r}")
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireError(f"message must be bytes, got {type(data).__name__}")
    size = memoryview(data).nbytes
    if size > max_bytes:
        raise WireError(f"message of {size} bytes exceeds max_bytes={max_bytes}")
    raw = _unpack(data, max_bytes)
    if not isinstance(raw, dict):
        raise WireError(f"message must be a msgpack map, got {type(raw).__name__}")
    if "v" not in raw:
        raise WireError("missing field 'v' (schema version)")
    if type(raw["v"]) is not int or raw["v"] != WIRE_VERSION:
        raise WireError(
            f"unsupported schema version 'v'={_short(raw['v'])}, expected {WIRE_VERSION}"
        )
    if "kind" not in raw:
        raise WireError("missing field 'kind'")
    kind = raw["kind"]
    if not isinstance(kind, str) or kind not in MESSAGE_TYPES:
        raise WireError(f"unknown message kind {_short(kind)}")
    cls = MESSAGE_TYPES[kind]
    if expect is not None and cls is not expect:
        raise WireError(f"expected kind {expect.KIND!r}, got {kind!r}")
    _check_keys(raw, {"v", "kind", *(name for name, _ in _SCHEMAS[cls])}, "")
    msg = cls(**_decode_fields(cls, raw, "", _Budget(max_bytes)))
    try:
        msg.validate()
    except ValueError as exc:
        raise WireError(f"invalid {kind} message: {exc}") from None
    return msg
