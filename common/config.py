"""Typed configuration: one dataclass per section, loaded from TOML presets and flag overrides.

The schema below is the single source of truth for every knob. Loading, presets and
validation live further down in this module.
"""

from __future__ import annotations

import difflib
import math
import re
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, get_type_hints

from common.episode import check_heightmap_range, reference_heightmap_max_m
from common.goal_graph import novel_graph, parse_objects
from common.goal_sets import parse_goal_set
from common.hardware import usable_cores
from common.precision import PRECISION_CHOICES

INITIALISATIONS = ("xavier", "torch")
"""``model.init`` choices, as ``common.model`` implements them."""

METHOD_DEFAULTS: dict[str, tuple[float, float]] = {
    "ours": (1.0, 0.0),
    "uvfa": (1.0, 0.0),
    "her": (1.0, 0.4),
    "neighbor": (1.0, 0.8),
    "shaped": (0.9, 0.0),
    "curriculum": (1.0, 0.0),
    "hdqn": (1.0, 0.0),
}
"""``run.method`` choices (``services.methods`` implements one module per name), each with
the discount and relabelling probability it trains with when ``learner.gamma`` and
``replay.relabel_prob`` are left at 0 (the paper's values)."""
META_CONTROLLER_METHODS = frozenset({"hdqn"})
"""Methods whose subgoals come from a learned meta-controller (``QNetwork.meta``) that the
learner trains beside the Q-maps, instead of from the planner."""
INFERENCE_MODES = ("local", "central")
"""``cluster.inference``: each actor runs its own copy of the network (local), or the
learner's process answers every actor's action requests (central)."""
TRAIN_GOALS = ("end_goals", "all_goals")
"""``run.train_goals``: training end goals drawn from Λ_h's end goals (the paper's text)
or from every goal of height <= h (the reference's UVFA)."""


@dataclass
class RunConfig:
    """What is trained and how long."""

    name: str = "local"
    seed: int = 0
    method: str = "ours"  # ours | uvfa | her | neighbor | shaped | curriculum | hdqn
    train_goals: str = "end_goals"  # end_goals: Λ_h's end goals | all_goals: every goal <= h
    max_height: int = 5  # Λ_h: end goals of max height h, 1..5
    env_steps: int = 250_000  # total environment steps; 0 = derived: 50_000 * max_height
    device: str = "auto"  # auto | cpu | cuda
    torch_threads: int = 0  # 0 = auto: divided among a cluster's processes (common.thread_plan)
    objects: str = ""  # novel objects of the goal graph: "" = the paper's | t | y | t,y
    goal_set: str = ""  # training and evaluation end goals: "" = Λ_h | a goal set (transfer)
    init_from: str = ""  # a checkpoint whose online weights a fresh run starts from
    stop_at_success: float = 0.0  # end at the first greedy evaluation at or above it; 0 = off
    tensorboard: bool = False  # also write TensorBoard event files beside metrics.jsonl
    keep_checkpoints: int = 3  # checkpoints/ckpt-<updates>.pt kept, newest first (>= 1)


@dataclass
class EnvConfig:
    """The PyBullet block domain."""

    sim_hz: int = 240
    settle_steps: int = 100  # physics steps after a place before the rest check
    max_settle_steps: int = 480  # hard bound on simulation after a place
    num_envs: int = 5  # simulators per actor (the single-process trainer is actor 0)
    spawn_min_gap_m: float = 0.02


@dataclass
class PolicyConfig:
    """Epsilon-greedy exploration over the Q-maps."""

    eps_start: float = 1.0
    eps_end: float = 0.0
    eps_anneal_steps: int = 0  # env steps to anneal over; 0 = the whole run
    noise_std_start: float = 0.5  # Gaussian noise on the Q-map at eps = 1
    noise_std_end: float = 0.05  # ... and at eps = 0
    random_pixel_prob: float = 0.01  # times eps: probability of a uniformly random pixel
    meta_eps_min: float = 0.1  # hdqn: the meta-controller explores at max(eps, this)
    subgoal_max_steps: int = 4  # m
    novelty_eps: bool = False  # explore only on subgoals holding a novel object


@dataclass
class ModelConfig:
    """The UNet Q-network."""

    width: float = 1.0  # channel multiplier; 1.0 is the paper's ~10.3 M parameters
    heightmap_max_m: float = 0.0  # top of the heightmap's range; 0 = 0.01 + 0.03 * max_height
    init: str = "xavier"  # xavier: Xavier-normal convs (the reference) | torch: PyTorch's default


@dataclass
class LearnerConfig:
    """Double DQN."""

    batch_size: int = 32
    lr: float = 1e-4
    gamma: float = 0.0  # 0 = the method's: 0.9 for shaped, else 1.0
    target_update_period: int = 1000  # optimizer steps between hard target copies
    updates_per_env_step: float = 0.4
    grad_clamp: float = 1.0  # element-wise gradient clamp
    precision: str = "auto"  # auto (the faster, measured) | fp32 | bf16 (autocast forward passes)
    learning_starts: int = 320  # env steps before the first update
    publish_every_updates: int = 50  # updates between the weights actors act with
    checkpoint_every_s: float = 300.0
    heightmap_augment: bool = False  # Perlin noise + blur on sampled heightmaps (common.augment)
    meta_gamma: float = 0.9  # hdqn: the meta-controller's discount per subgoal choice


@dataclass
class ReplayConfig:
    """Episode replay."""

    capacity_episodes: int = 30_000
    samples_per_insert: float = 0.0  # 0 = derived: batch_size * updates_per_env_step
    relabel_prob: float = 0.0  # 0 = the method's: her 0.4, neighbor 0.8 (others never relabel)


@dataclass
class EvalConfig:
    """Evaluation during and after training."""

    trials: int = 10  # per goal
    every_env_steps: int = 0  # 0 = only at the end
    policy: str = "greedy"  # greedy (argmax) | final (training's eps-0 policy: Q-map noise)


@dataclass
class ClusterConfig:
    """Distributed run: Zenoh and metrics."""

    actors: int = 2  # 0 = derived: usable cores less 2
    zenoh_listen: str = "tcp/127.0.0.1:7447"
    zenoh_router: str = ""  # a router endpoint when deployed; empty = peer mode
    zenoh_tls_ca: str = ""  # CA certificate (PEM) a tls/ router endpoint is checked against
    metrics_port: int = 9100  # first port; each process takes the next free one
    max_message_bytes: int = 64 * 1024 * 1024
    max_restarts: int = 5  # `gspl up` restarts a process at most this often per window...
    restart_window_s: float = 60.0  # ...of this many seconds; the next exit stops the run
    ack_log: bool = False  # each actor logs every acknowledged episode's digest (runs/<run>/acks/)
    inference: str = "local"  # local: each actor runs the network | central: the learner's process
    inference_max_batch: int = 64  # central: most observations in one forward pass
    inference_wait_ms: float = 2.0  # central: how long a batch waits for more after its first


@dataclass
class Config:
    """The whole configuration of a run."""

    run: RunConfig = field(default_factory=RunConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    learner: LearnerConfig = field(default_factory=LearnerConfig)
    replay: ReplayConfig = field(default_factory=ReplayConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)


# --- loading -------------------------------------------------------------------------------------
#
# A config is built in layers, each checked as it is applied so that an error names its source:
# the dataclass defaults, then a preset (common/presets/<name>.toml), then an optional TOML file,
# then "section.key=value" overrides. The merged values are validated, and `resolve_derived` (the
# one place that gives the "0 = derived" fields their meaning) fills in the derived values.

PRESETS_DIR = Path(__file__).with_name("presets")

_SECTION_TYPES: dict[str, type] = get_type_hints(Config)
_KEY_TYPES: dict[str, dict[str, type]] = {
    section: get_type_hints(cls) for section, cls in _SECTION_TYPES.items()
}
_DOTTED_KEYS: list[str] = [f"{s}.{k}" for s, keys in _KEY_TYPES.items() for k in keys]
_BOOL_WORDS = {"true": True, "1": True, "false": False, "0": False}


class ConfigError(ValueError):
    """A bad configuration: unknown preset, section or key, wrong type or value out of range."""


def available_presets() -> list[str]:
    """The names of the bundled presets, sorted."""
    return sorted(p.stem for p in PRESETS_DIR.glob("*.toml"))


def load_config(
    preset: str | None = "paper", path: Path | None = None, overrides: Sequence[str] = ()
) -> Config:
    """Build, validate and resolve a Config: defaults < preset < TOML file < overrides.

    Overrides are "section.key=value", the value parsed by the field's type (bool from
    true/false/1/0). Raises ConfigError before any work is done.
    """
    values = config_to_dict(Config())
    if preset is not None:
        _apply_layer(values, _read_preset(preset), f"preset {preset!r}")
    if path is not None:
        _apply_layer(values, _read_toml_file(Path(path)), str(path))
    for text in overrides:
        section, key, raw = _split_override(text)
        _check_key(section, key)
        dotted = f"{section}.{key}"
        values[section][key] = _coerce(_parse_text(raw, _type_of(dotted), dotted), dotted)
    cfg = _build(values)
    validate(cfg)
    resolved = resolve_derived(cfg)
    try:
        check_heightmap_range(resolved.model.heightmap_max_m, resolved.run.max_height)
    except ValueError as exc:
        raise ConfigError(f"model.heightmap_max_m: {exc}") from None
    if resolved.learner.learning_starts >= resolved.run.env_steps:
        raise ConfigError(
            f"learner.learning_starts: must be below run.env_steps "
            f"({resolved.run.env_steps!r}), got {resolved.learner.learning_starts!r}"
        )
    return resolved


def config_from_dict(d: Mapping[str, Any]) -> Config:
    """A validated Config from {section: {key: value}} laid over the defaults (not resolved)."""
    values = config_to_dict(Config())
    _apply_layer(values, d, "config")
    cfg = _build(values)
    validate(cfg)
    return cfg


def config_to_dict(cfg: Config) -> dict[str, dict[str, Any]]:
    """The config as plain nested dicts {section: {key: value}}, in schema order."""
    return asdict(cfg)


def dump_toml(cfg: Config) -> str:
    """The config as a TOML document; loading it back gives an equal Config."""
    lines = ["# gspl configuration"]
    for section, values in config_to_dict(cfg).items():
        lines += ["", f"[{section}]"]
        lines += [f"{k} = {_toml_value(v, f'{section}.{k}')}" for k, v in values.items()]
    return "\n".join(lines) + "\n"


def resolve_derived(cfg: Config) -> Config:
    """A copy with the derived values filled in; resolving twice changes nothing.

    - run.env_steps 0 -> 50_000 * run.max_height (the paper's budget per unit of height)
    - policy.eps_anneal_steps 0 -> run.env_steps (epsilon anneals over the whole run)
    - replay.samples_per_insert 0 -> learner.batch_size * learner.updates_per_env_step
    - model.heightmap_max_m 0 -> the reference's range for run.max_height
    - learner.gamma and replay.relabel_prob 0 -> the method's (``METHOD_DEFAULTS``)
    - run.objects -> its letters in extension order (``"y,t"`` -> ``"t,y"``)
    - cluster.actors 0 -> this machine's usable cores less 2 (the learner's and replay's),
      at least 1
    """
    env_steps = cfg.run.env_steps or 50_000 * cfg.run.max_height
    anneal = cfg.policy.eps_anneal_steps or env_steps
    spi = cfg.replay.samples_per_insert or cfg.learner.batch_size * cfg.learner.updates_per_env_step
    heightmap_max_m = cfg.model.heightmap_max_m or reference_heightmap_max_m(cfg.run.max_height)
    gamma, relabel = METHOD_DEFAULTS[cfg.run.method]
    objects = ",".join(parse_objects(cfg.run.objects))
    actors = cfg.cluster.actors or max(1, usable_cores() - 2)
    return replace(
        cfg,
        cluster=replace(cfg.cluster, actors=actors),
        run=replace(cfg.run, env_steps=env_steps, objects=objects),
        model=replace(cfg.model, heightmap_max_m=heightmap_max_m),
        policy=replace(cfg.policy, eps_anneal_steps=anneal),
        learner=replace(cfg.learner, gamma=cfg.learner.gamma or gamma),
        replay=replace(
            cfg.replay,
            samples_per_insert=float(spi),
            relabel_prob=cfg.replay.relabel_prob or relabel,
        ),
    )


def validate(cfg: Config) -> None:
    """Check every value's type and range; raise one ConfigError listing all problems."""
    problems: list[str] = []
    for section, keys in _KEY_TYPES.items():
        for key in keys:
            dotted = f"{section}.{key}"
            value = getattr(getattr(cfg, section), key)
            try:
                _coerce(value, dotted)
            except ConfigError as e:
                problems.append(str(e))
                continue
            problem = _RULES[dotted](value)
            if problem:
                problems.append(f"{dotted}: {problem}")
    if not problems:
        if cfg.policy.eps_end > cfg.policy.eps_start:
            problems.append(
                f"policy.eps_end: must be <= policy.eps_start ({cfg.policy.eps_start!r}), "
                f"got {cfg.policy.eps_end!r}"
            )
        tls_router = cfg.cluster.zenoh_router.startswith("tls/")
        if tls_router != bool(cfg.cluster.zenoh_tls_ca):
            problems.append(
                "cluster.zenoh_tls_ca: a tls/ cluster.zenoh_router needs its CA certificate, "
                "and the CA is used only with one "
                f"(router {cfg.cluster.zenoh_router!r}, CA {cfg.cluster.zenoh_tls_ca!r})"
            )
        if cfg.run.goal_set:
            problems += _goal_set_problems(cfg)
        if cfg.env.max_settle_steps < cfg.env.settle_steps:
            problems.append(
                f"env.max_settle_steps: must be >= env.settle_steps ({cfg.env.settle_steps!r}), "
                f"got {cfg.env.max_settle_steps!r}"
            )
        if cfg.run.stop_at_success > 0 and cfg.eval.every_env_steps == 0:
            problems.append(
                "run.stop_at_success: needs periodic evaluations to stop at; set "
                f"eval.every_env_steps above 0 (got stop_at_success {cfg.run.stop_at_success!r})"
            )
        if cfg.run.init_from and cfg.run.method in META_CONTROLLER_METHODS:
            problems.append(
                f"run.init_from: not supported with run.method {cfg.run.method!r} (its "
                "meta-controller chooses among the graph's goals, which a new graph changes)"
            )
        if cfg.cluster.inference == "central":
            problems += _central_inference_problems(cfg)
    if problems:
        raise ConfigError("; ".join(problems))


def _central_inference_problems(cfg: Config) -> list[str]:
    """Why the run cannot act through the learner's inference role."""
    problems = []
    if cfg.run.method in META_CONTROLLER_METHODS:
        problems.append(
            f"cluster.inference: central serves the Q-maps only, and run.method "
            f"{cfg.run.method!r} chooses subgoals with the network in the actor; use local"
        )
    if cfg.cluster.inference_max_batch < cfg.env.num_envs:
        problems.append(
            f"cluster.inference_max_batch: must be >= env.num_envs ({cfg.env.num_envs!r}), "
            f"so that one actor's request fits, got {cfg.cluster.inference_max_batch!r}"
        )
    return problems


def _goal_set_problems(cfg: Config) -> list[str]:
    """Why ``run.goal_set`` does not fit the run's graph (``run.objects``) or height."""
    try:
        graph = novel_graph(cfg.run.objects)
        goals = parse_goal_set(graph, cfg.run.goal_set)
    except ValueError as exc:
        return [f"run.goal_set: {exc}"]
    tallest = max(goals, key=graph.height)
    if graph.height(tallest) > cfg.run.max_height:
        return [
            f"run.goal_set: goal {graph.name(tallest)!r} has {graph.height(tallest)} layers, "
            f"more than run.max_height ({cfg.run.max_height!r}), which sets episode lengths"
        ]
    return []


# --- reading layers ------------------------------------------------------------------------------


def _read_preset(name: str) -> dict[str, Any]:
    names = available_presets()
    if name not in names:
        raise ConfigError(f"unknown preset {name!r}; available presets: {', '.join(names)}")
    text = (PRESETS_DIR / f"{name}.toml").read_text(encoding="utf-8")
    return _parse_toml(text, f"preset {name!r}")


def _read_toml_file(path: Path) -> dict[str, Any]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"config file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"cannot read config file {path}: {e}") from None
    return _parse_toml(text, str(path))


def _parse_toml(text: str, source: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{source}: invalid TOML: {e}") from None


RETIRED_KEYS: dict[str, float | None] = {
    "replay.priority_exponent": 0.0,
    "replay.importance_exponent": None,
}
"""Keys of retired features (prioritized replay) that configs saved before still hold:
dropped when they hold the value that kept the feature off (None: any value), refused
otherwise."""


def _retired(dotted: str, value: Any) -> bool:
    """True for a retired key holding its off value; ConfigError for any other value."""
    if dotted not in RETIRED_KEYS:
        return False
    off = RETIRED_KEYS[dotted]
    if off is not None and value != off:
        raise ConfigError(f"{dotted}: prioritized replay is retired; only {off!r} is read")
    return True


def _apply_layer(values: dict[str, dict[str, Any]], layer: Mapping[str, Any], source: str) -> None:
    """Check `layer` against the schema and write its values into `values`."""
    try:
        for section, table in layer.items():
            if not isinstance(table, Mapping):
                if section in _SECTION_TYPES:
                    raise ConfigError(f"{section}: expected a [{section}] table, got {table!r}")
                raise ConfigError(
                    f"{section!r} is not a section; keys belong in a [section] table"
                    f"{_hint(section, section)}"
                )
            if section not in _SECTION_TYPES and not table:
                matches = difflib.get_close_matches(section, list(_SECTION_TYPES), n=1)
                hint = f" (did you mean {matches[0]!r}?)" if matches else ""
                raise ConfigError(f"unknown section {section!r}{hint}")
            for key, value in table.items():
                dotted = f"{section}.{key}"
                if _retired(dotted, value):
                    continue
                _check_key(section, key)
                values[section][key] = _coerce(value, dotted)
    except ConfigError as e:
        raise ConfigError(f"{source}: {e}") from None


def _split_override(text: str) -> tuple[str, str, str]:
    dotted, sep, raw = text.partition("=")
    parts = dotted.strip().split(".")
    if not sep or len(parts) != 2 or not all(parts):
        hint = _hint(parts[0], parts[0]) if len(parts) == 1 and parts[0] else ""
        raise ConfigError(f"malformed override {text!r}: expected 'section.key=value'{hint}")
    return parts[0], parts[1], raw.strip()


def _check_key(section: str, key: str) -> None:
    dotted = f"{section}.{key}"
    if section not in _SECTION_TYPES:
        raise ConfigError(f"unknown section {section!r} in {dotted!r}{_hint(dotted, key)}")
    if key not in _KEY_TYPES[section]:
        raise ConfigError(f"unknown key {dotted!r}{_hint(dotted, key)}")


def _hint(dotted: str, key: str) -> str:
    """' (did you mean ...?)': the same key in another section, else the closest dotted key."""
    same_name = [d for d in _DOTTED_KEYS if d.endswith(f".{key}")]
    matches = same_name or difflib.get_close_matches(dotted, _DOTTED_KEYS, n=1)
    return f" (did you mean {matches[0]!r}?)" if matches else ""


# --- values --------------------------------------------------------------------------------------


def _type_of(dotted: str) -> type:
    section, key = dotted.split(".")
    return _KEY_TYPES[section][key]


def _coerce(value: Any, dotted: str) -> Any:
    """`value` as the field's type (an int is accepted for a float), or ConfigError."""
    typ = _type_of(dotted)
    if typ is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if type(value) is not typ:
        raise ConfigError(f"{dotted}: expected {typ.__name__}, got {value!r}")
    if typ is float and not math.isfinite(value):
        raise ConfigError(f"{dotted}: expected a finite float, got {value!r}")
    return value


def _parse_text(raw: str, typ: type, dotted: str) -> Any:
    """An override's text as a value of `typ` (the field `dotted`)."""
    if typ is str:
        return raw
    if typ is bool and raw.lower() in _BOOL_WORDS:
        return _BOOL_WORDS[raw.lower()]
    if typ in (int, float):
        try:
            return typ(raw)
        except ValueError:
            pass
    raise ConfigError(f"{dotted}: expected {typ.__name__}, got {raw!r}")


def _build(values: Mapping[str, Mapping[str, Any]]) -> Config:
    return Config(**{s: cls(**values[s]) for s, cls in _SECTION_TYPES.items()})


_TOML_ESCAPES = {
    '"': '\\"',
    "\\": "\\\\",
    "\b": "\\b",
    "\t": "\\t",
    "\n": "\\n",
    "\f": "\\f",
    "\r": "\\r",
}


def _toml_value(value: Any, dotted: str) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)  # repr round-trips floats; inf and nan are TOML words too
    if isinstance(value, str):
        escaped = (
            _TOML_ESCAPES.get(c, f"\\u{ord(c):04X}" if ord(c) < 0x20 or ord(c) == 0x7F else c)
            for c in value
        )
        return '"' + "".join(escaped) + '"'
    raise ConfigError(f"{dotted}: cannot write {value!r} as TOML")


# --- validation rules: one per key, each returns the problem or None ----------------------------

Rule = Callable[[Any], str | None]


def _at_least(low: float) -> Rule:
    return lambda v: None if v >= low else f"must be >= {low}, got {v!r}"


def _positive(v: float) -> str | None:
    return None if v > 0 else f"must be > 0, got {v!r}"


def _between(low: float, high: float) -> Rule:
    return lambda v: None if low <= v <= high else f"must be in [{low}, {high}], got {v!r}"


EVAL_POLICIES = ("greedy", "final")
"""``eval.policy``: greedy (pure argmax) | final (training's eps-0 policy: Q-map noise)."""


def _one_of(*choices: str) -> Rule:
    return lambda v: None if v in choices else f"must be one of {'|'.join(choices)}, got {v!r}"


_EVAL_POLICY = _one_of(*EVAL_POLICIES)


def checked_eval_policy(policy: str, what: str = "eval.policy") -> str:
    """``policy`` when the ``eval.policy`` rule accepts it, else ValueError naming ``what``."""
    error = _EVAL_POLICY(policy)
    if error is not None:
        raise ValueError(f"{what} {error}")
    return policy


_PROBABILITY = _between(0, 1)
_RUN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
_ENDPOINT = re.compile(r"(?P<proto>[a-z][a-z0-9-]*)/(?P<address>[^#?]+)(?:[#?].*)?")
_HOST_PORT = re.compile(r"(?:\[(?P<ipv6>[0-9A-Fa-f:.]+)\]|(?P<host>[^:/\[\]]+)):(?P<port>[0-9]+)")
_PORTED_PROTOCOLS = {"tcp", "udp", "tls", "quic", "ws"}


def _run_name(v: str) -> str | None:
    if _RUN_NAME.fullmatch(v):
        return None
    return f"must be letters, digits, '_', '.' or '-' and start with a letter or digit, got {v!r}"


def _objects(v: str) -> str | None:
    try:
        parse_objects(v)
    except ValueError as exc:
        return str(exc)
    return None


def endpoint_host(endpoint: str) -> str:
    """The host of a ``proto/<host>:<port>`` Zenoh endpoint (an IPv6 one without its
    brackets), or "" for an endpoint without one (``unixsock-stream/...``)."""
    m = _ENDPOINT.fullmatch(endpoint)
    hp = _HOST_PORT.fullmatch(m["address"]) if m is not None else None
    return "" if hp is None else hp["ipv6"] or hp["host"]


def _endpoint(v: str) -> str | None:
    m = _ENDPOINT.fullmatch(v)
    if m is None:
        return f"must be a Zenoh endpoint like 'tcp/127.0.0.1:7447', got {v!r}"
    if m["proto"] in _PORTED_PROTOCOLS:
        hp = _HOST_PORT.fullmatch(m["address"])
        if hp is None or not 1 <= int(hp["port"]) <= 65535:
            return f"must be '{m['proto']}/<host>:<port>' with a port in 1..65535, got {v!r}"
    return None


_RULES: dict[str, Rule] = {
    "run.name": _run_name,
    "run.seed": _at_least(0),
    "run.method": _one_of(*METHOD_DEFAULTS),
    "run.train_goals": _one_of(*TRAIN_GOALS),
    "run.max_height": _between(1, 5),
    "run.env_steps": _at_least(0),
    "run.device": _one_of("auto", "cpu", "cuda"),
    "run.torch_threads": _at_least(0),
    "run.objects": _objects,
    "run.goal_set": lambda v: None,  # checked against the graph in `validate`
    "run.init_from": lambda v: None,  # read when a fresh run starts
    "run.stop_at_success": _PROBABILITY,
    "run.tensorboard": lambda v: None,  # a bool, checked by its type
    "run.keep_checkpoints": _positive,
    "env.sim_hz": _positive,
    "env.settle_steps": _positive,
    "env.max_settle_steps": _positive,
    "env.num_envs": _positive,
    "env.spawn_min_gap_m": _at_least(0),
    "policy.eps_start": _PROBABILITY,
    "policy.eps_end": _PROBABILITY,
    "policy.eps_anneal_steps": _at_least(0),
    "policy.noise_std_start": _at_least(0),
    "policy.noise_std_end": _at_least(0),
    "policy.random_pixel_prob": _PROBABILITY,
    "policy.meta_eps_min": _PROBABILITY,
    "policy.subgoal_max_steps": _positive,
    "policy.novelty_eps": lambda v: None,
    "model.width": _positive,
    "model.heightmap_max_m": _at_least(0),
    "model.init": _one_of(*INITIALISATIONS),
    "learner.batch_size": _positive,
    "learner.lr": _positive,
    "learner.gamma": _PROBABILITY,
    "learner.target_update_period": _positive,
    "learner.updates_per_env_step": _positive,
    "learner.grad_clamp": _positive,
    "learner.precision": _one_of(*PRECISION_CHOICES),
    "learner.learning_starts": _at_least(0),
    "learner.publish_every_updates": _positive,
    "learner.checkpoint_every_s": _positive,
    "learner.heightmap_augment": lambda v: None,
    "learner.meta_gamma": _PROBABILITY,
    "replay.capacity_episodes": _positive,
    "replay.samples_per_insert": _at_least(0),
    "replay.relabel_prob": _PROBABILITY,
    "eval.trials": _positive,
    "eval.every_env_steps": _at_least(0),
    "eval.policy": _EVAL_POLICY,
    "cluster.actors": _at_least(0),
    "cluster.zenoh_listen": _endpoint,
    "cluster.zenoh_router": lambda v: None if v == "" else _endpoint(v),
    "cluster.zenoh_tls_ca": lambda v: None,
    "cluster.metrics_port": _between(1, 65535),
    "cluster.max_message_bytes": _positive,
    "cluster.max_restarts": _at_least(0),
    "cluster.restart_window_s": _positive,
    "cluster.ack_log": lambda v: None,  # a bool, checked by its type
    "cluster.inference": _one_of(*INFERENCE_MODES),
    "cluster.inference_max_batch": _positive,
    "cluster.inference_wait_ms": _at_least(0),
}
