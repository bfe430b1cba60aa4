"""Typed configuration: one dataclass per section, loaded from TOML presets and flag overrides.

The schema below is the single source of truth for every knob. Loading, presets and
validation live further down in this module.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class RunConfig:
    """What is trained and how long."""

    name: str = "local"
    seed: int = 0
    method: str = "ours"  # ours | uvfa (later: her, neighbor, shaped, curriculum)
    max_height: int = 5  # Λ_h: end goals of max height h, 1..5
    env_steps: int = 250_000  # total environment steps of the run
    device: str = "auto"  # auto | cpu | cuda
    torch_threads: int = 0  # 0 = torch default


@dataclass
class EnvConfig:
    """The PyBullet block domain."""

    sim_hz: int = 240
    settle_steps: int = 100  # physics steps after a place before the rest check
    max_settle_steps: int = 480  # hard bound on simulation after a place
    num_envs: int = 5  # parallel environments in the single-process trainer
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
    subgoal_max_steps: int = 4  # m


@dataclass
class ModelConfig:
    """The UNet Q-network."""

    width: float = 1.0  # channel multiplier; 1.0 is the paper's ~10.3 M parameters


@dataclass
class LearnerConfig:
    """Double DQN."""

    batch_size: int = 32
    lr: float = 1e-4
    gamma: float = 1.0
    target_update_period: int = 1000  # optimizer steps between hard target copies
    updates_per_env_step: float = 0.4
    grad_clamp: float = 1.0  # element-wise gradient clamp
    learning_starts: int = 320  # env steps before the first update
    publish_every_updates: int = 50  # weights broadcast period (distributed)
    checkpoint_every_s: float = 300.0


@dataclass
class ReplayConfig:
    """Episode replay."""

    capacity_episodes: int = 30_000
    relabel: str = "none"  # none | her | neighbor
    relabel_prob: float = 0.0
    samples_per_insert: float = 0.0  # 0 = derived: batch_size * updates_per_env_step
    spi_tolerance: float = 0.5  # allowed relative deviation before someone is slowed


@dataclass
class EvalConfig:
    """Evaluation during and after training."""

    trials: int = 10  # per goal
    every_env_steps: int = 0  # 0 = only at the end


@dataclass
class ClusterConfig:
    """Distributed run: Zenoh and metrics."""

    actors: int = 2
    zenoh_listen: str = "tcp/127.0.0.1:7447"
    zenoh_router: str = ""  # a router endpoint when deployed; empty = peer mode
    metrics_port: int = 9100  # first port; each process takes the next free one
    max_message_bytes: int = 64 * 1024 * 1024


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
