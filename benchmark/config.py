"""Typed config schema, YAML loading and ``key.sub=value`` overrides.

Every number of the benchmark lives here; presets are in ``configs/``. Unknown keys and wrong
types are :class:`ConfigError`, naming the key, the file and the valid keys.
"""

from __future__ import annotations

import hashlib
import json
from importlib.resources import files
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    field_validator,
    model_serializer,
    model_validator,
)

from scenecl.benchmark.errors import ConfigError
from scenecl.benchmark.files import write_text_atomic
from scenecl.benchmark.path_names import Name, StrategyName
from scenecl.mapping.nyu40 import NUM_CLASSES


class Section(BaseModel):
    """The base of every config section: unknown keys, wrong types and non-finite numbers (nan,
    inf) are errors, also on assignment."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True, allow_inf_nan=False)


def _no_duplicates(items: list) -> list:
    # lists that are sets (seeds, scenes): a repeat would run its jobs twice and count them twice
    repeated = list(dict.fromkeys(x for x in items if items.count(x) > 1))
    if repeated:
        raise ValueError(f"{', '.join(map(str, repeated))} listed more than once")
    return items


def _ordered(low: str, high: str, strict: bool = False):
    """A section's check that field ``low`` is at most (``strict``: below) field ``high``."""
    def check(section):
        a, b = getattr(section, low), getattr(section, high)
        if a > b or (strict and a == b):
            raise ValueError(f"{low} ({a}) must be {'below' if strict else 'at most'} "
                             f"{high} ({b})")
        return section

    return model_validator(mode="after")(check)


Seed = Annotated[int, Field(ge=0, le=2**32 - 1)]  # what every RNG's seeding takes
FrameSize = tuple[Annotated[int, Field(ge=1)], Annotated[int, Field(ge=1)]]  # (height, width)
NameSet = Annotated[list[Name], AfterValidator(_no_duplicates)]
SceneNumber = Annotated[int, Field(ge=0)]


class ShiftConfig(Section):
    """The domain shift of the adaptation scenes from the pre-training rooms: named factors,
    each a strength in [0, 1] (0 = as in pre-training). The default is 0.5 of every factor's
    full strength (materials: 0.5 × 0.3), frozen by ``scenecl calibrate`` on the dev scenes
    (``results/calibration/``); what each does is in
    :mod:`scenecl.benchmark.data.synthetic.shift`."""

    materials: float = Field(0.15, ge=0.0, le=1.0,
                             description="share of materials drawn from the target-style variants")
    illumination: float = Field(0.5, ge=0.0, le=1.0,
                                description="lighting moved towards warm, dim evening light")
    view_dependent: float = Field(0.5, ge=0.0, le=1.0,
                                  description="glossy floors, furniture and screens: highlights")
    sensor: float = Field(0.5, ge=0.0, le=1.0,
                          description="more motion blur and noise, drifting exposure and white "
                                      "balance")
    viewpoint: float = Field(0.5, ge=0.0, le=1.0,
                             description="close-ups, partial views, low and high cameras")
    clutter: float = Field(0.5, ge=0.0, le=1.0,
                           description="extra objects on the floor that occlude the furniture")


class PoseErrorConfig(Section):
    """How far the poses the adaptation scenes' files record (``pose/<n>.txt``) are from the
    poses their frames were rendered from, as a reconstruction system leaves them: a drift that
    wanders along the trajectory plus per-frame jitter. All 0 (the default): exact poses. A
    ScanNet-like setting (an estimate, README "Realism factors"): drift_cm 2, drift_deg 0.5,
    jitter_mm 2, jitter_deg 0.1. See :mod:`scenecl.benchmark.data.synthetic.pose_error`."""

    drift_cm: float = Field(0.0, ge=0.0, le=50.0, description="RMS over a sequence of the "
                            "position drift (cm; 0 at the first frame, a random walk in the "
                            "distance walked)")
    drift_deg: float = Field(0.0, ge=0.0, le=10.0, description="RMS over a sequence of the "
                             "orientation drift (degrees)")
    jitter_mm: float = Field(0.0, ge=0.0, le=50.0, description="RMS per-frame position error "
                             "on top of the drift (mm)")
    jitter_deg: float = Field(0.0, ge=0.0, le=5.0, description="RMS per-frame orientation "
                              "error on top of the drift (degrees)")


class LabelFiltConfig(Section):
    """Unlabelled (0) pixels in the written ``label-filt/`` images of every scene (pre-training
    rooms included), as ScanNet's 2D labels have them. 0 = unknown, never a class: losses,
    scores and the map ignore it. All 0 (the default): every surface of an annotated object is
    labelled. A ScanNet-like setting (an estimate, README "Realism factors"): boundary_px 6,
    unannotated 0.1. See :mod:`scenecl.benchmark.data.synthetic.label_filt`."""

    boundary_px: float = Field(0.0, ge=0.0, le=50.0, description="pixels on either side of a "
                               "boundary between two objects left unlabelled, at ScanNet's "
                               "1296-pixel-wide colour resolution (scaled to the written width)")
    unannotated: float = Field(0.0, ge=0.0, le=1.0, description="probability that an object or "
                               "surface (wall, floor, ...) is left unannotated in a sequence")


# factors added after data had been generated: left out of the config's dump while off, so the
# config hashes, cache keys and run records of that data stay what they were
_OFF_UNLESS_SET = ("pose_error", "label_filt")


def _without_defaults(section: BaseModel, dump: dict, keys: tuple[str, ...]) -> dict:
    """``dump`` without the sub-sections ``keys`` that hold their defaults: sections added after
    runs had been made, so those runs' config hashes stay what they were."""
    for k in keys:
        if getattr(section, k) == type(getattr(section, k))():
            dump.pop(k)
    return dump


class SyntheticConfig(Section):
    """The embedded benchmark written in ScanNet's layout by ``scenecl generate``."""

    seed: Seed = 0
    pretrain_rooms: int = Field(40, ge=2)
    pretrain_frames_per_room: int = Field(60, ge=1)
    adaptation_scenes: int = Field(5, ge=1, le=100)
    sequences_per_scene: int = Field(3, ge=1, le=3)
    frames_per_sequence: int = Field(60, ge=5)
    depth_size: FrameSize = (240, 320)
    color_scale: int = Field(2, ge=1, description="colour resolution = depth resolution × this")
    shift: ShiftConfig = Field(default_factory=ShiftConfig,
                               description="the adaptation scenes' domain shift, by factor")
    revisit: float = Field(0.25, ge=0.0, lt=1.0,
                           description="share of each adaptation sequence that walks back along "
                                       "its path (real scans return through the room), so the "
                                       "held-out end sees surfaces its start mapped; 0 = the "
                                       "control: no return walk")
    pose_error: PoseErrorConfig = Field(
        default_factory=PoseErrorConfig,
        description="error of the adaptation scenes' recorded poses (default: exact)")
    label_filt: LabelFiltConfig = Field(
        default_factory=LabelFiltConfig,
        description="unlabelled pixels in every scene's 2D labels (default: none)")
    invalid_pose_fraction: float = Field(0.02, ge=0.0, lt=0.5)
    noise: float = Field(1.0, ge=0.0, description="scales every sensor effect; 0 = clean")
    max_depth: float = Field(5.0, gt=0.0, description="depth sensor range (m); beyond = missing")
    workers: int = Field(0, ge=0, description="generator processes; 0 = one per CPU core")

    @model_serializer(mode="wrap")
    def _leave_out_what_is_off(self, handler):
        return _without_defaults(self, handler(self), _OFF_UNLESS_SET)


class DataConfig(Section):
    """The data set (its reader and where it is), and how it is split and subsampled."""

    source: str = Field("synthetic", description="the data set's reader: synthetic, scannet, or "
                        "'package.module:Reader' for your own (docs: Adding a dataset)")
    root: str = "data/synthetic"
    labels_tsv: str = "scannetv2-labels.combined.tsv"
    scenes: NameSet = Field(["scene0000", "scene0001", "scene0002", "scene0003", "scene0004"],
                            min_length=1, description="the adaptation scenes, in order")
    pretrain_scenes: NameSet | Literal["rest"] = "rest"
    pretrain_scene_range: tuple[SceneNumber, SceneNumber] | None = Field(
        None, description="inclusive scene numbers for 'rest', e.g. (11, 706) on ScanNet"
    )
    frame_step: int = Field(1, ge=1, description="use every n-th frame of adaptation sequences")
    pretrain_frame_step: int = Field(1, ge=1)
    pretrain_max_frames: int | None = Field(None, ge=1)
    image_size: FrameSize = (128, 160)
    adapt_fraction: float = Field(0.8, gt=0.0, lt=1.0)
    pretrain_test_fraction: float = Field(0.2, gt=0.0, lt=1.0)
    on_bad_frame: Literal["error", "skip"] = "error"
    cache_dir: str = ".cache/scenecl"

    @field_validator("source")
    @classmethod
    def _reader_name(cls, v: str) -> str:
        # the form only: the reader is imported and checked before a run (data/reader.py)
        module, _, attr = v.partition(":")
        if v not in ("synthetic", "scannet") and not (module and attr.isidentifier()):
            raise ValueError(f"{v!r} is neither a built-in reader (synthetic, scannet) nor "
                             "'package.module:Reader'")
        return v

    @field_validator("image_size")
    @classmethod
    def _multiple_of_32(cls, v: tuple[int, int]) -> tuple[int, int]:
        # Fast-SCNN fuses a 1/32 map upsampled x4 into a 1/8 map.
        if v[0] % 32 or v[1] % 32:
            raise ValueError(f"{v[0]}x{v[1]}: height and width must be multiples of 32")
        return v

    @field_validator("pretrain_scene_range")
    @classmethod
    def _range_order(cls, v):
        if v is not None and v[0] > v[1]:
            raise ValueError(f"{v}: the first scene number must not be above the last")
        return v


class MappingConfig(Section):
    """Semantic mapping and pseudo-label rendering (``mapping``): the backend and the built-in
    semantic TSDF's options."""

    backend: str = Field(
        "tsdf", description="the map: tsdf (the semantic TSDF) or 'package.module:Class', a "
        "LabelMapper of one's own (docs/extending/mapping.md)")
    voxel_size: float = Field(0.03, gt=0.0, description="metres")
    truncation_voxels: float = Field(4.0, gt=0.0, description="TSDF truncation, in voxels")
    depth_min: float = Field(0.1, ge=0.0, description="metres; nearer readings are ignored")
    depth_max: float = Field(5.0, gt=0.0, description="metres; farther readings are ignored")
    measurement_prob: float = Field(
        0.6, gt=0.5, lt=1.0, description="Kimera's p: P(c) ∝ (p/(1-p))^count; sets confidence"
    )
    min_confidence: float = Field(0.0, ge=0.0, le=1.0, description="undefined below this")
    fallback: Literal["ignore", "prediction"] = "prediction"
    block_count: int = Field(
        4000, ge=64, description="initial hash capacity in 8³-voxel blocks; grows on demand"
    )
    weight_threshold: float = Field(
        1.0, ge=0.0, description="minimum TSDF weight (observations) of a meshed voxel"
    )
    label_stride: int = Field(
        0, ge=0, description="every n-th depth pixel votes for its voxel's class; 0 = auto "
        "(a voxel at depth_max keeps 1.5 votes per side: 2 for 640-wide depth at 3 cm), 1 = all"
    )
    device: str = Field("auto", description="TSDF device: cpu, cuda, cuda:N or auto")

    _depth_range = _ordered("depth_min", "depth_max", strict=True)

    @model_serializer(mode="wrap")
    def _leave_out_the_default_backend(self, handler):
        # added after runs and caches had been made: the built-in is left out of the dump, so
        # their config hashes and pseudo-label cache keys stay what they were
        d = handler(self)
        if self.backend == type(self).model_fields["backend"].default:
            d.pop("backend")
        return d


class ModelConfig(Section):
    name: str = Field("fast_scnn", description="registered network, or 'package.module:name'")
    num_classes: int = Field(
        NUM_CLASSES, description="network outputs: NYU40 ids 1..40 = class 0..39 (fixed)"
    )
    aux: bool = Field(False, description="auxiliary deep-supervision heads during pre-training")
    aux_weight: float = Field(0.4, ge=0.0, description="weight of each auxiliary loss")
    options: dict[str, Any] = Field({}, description="extra keyword arguments of the network")
    pretrained_checkpoint: str | None = Field(
        None, description="use this checkpoint instead of pre-training (scenecl run)"
    )

    @field_validator("num_classes")
    @classmethod
    def _nyu40(cls, v: int) -> int:
        # Kept so that saved configs still load; data, mapping and metrics are NYU40 throughout.
        if v != NUM_CLASSES:
            raise ValueError(
                f"the label space is NYU40 ({NUM_CLASSES} classes); other label spaces are not "
                "supported"
            )
        return v


class AugmentConfig(Section):
    """Joint image/label augmentation (benchmark/data/augment.py); all off = identity."""

    color_jitter: float = Field(0.3, ge=0.0, le=1.0, description="brightness/contrast/saturation ±")
    hflip: bool = True
    scale: tuple[float, float] = Field((0.75, 1.5), description="random scale, cropped back")

    @field_validator("scale")
    @classmethod
    def _scale_order(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not 0 < v[0] <= v[1]:
            raise ValueError(f"scale {v}: need 0 < low <= high")
        return v


class PretrainConfig(Section):
    epochs: int = Field(12, ge=1)
    schedule_epochs: int | None = Field(None, ge=1, description="poly decay horizon; None = epochs")
    batch_size: int = Field(8, ge=1)
    lr: float = Field(1e-3, gt=0.0)
    lr_end: float = Field(1e-6, ge=0.0)
    poly_power: float = Field(0.9, ge=0.0)
    weight_decay: float = Field(0.0, ge=0.0)
    augment: AugmentConfig = AugmentConfig()
    num_workers: int = Field(0, ge=0)
    seed: Seed = Field(0, description="initialisation, data order and augmentation draws")
    per_seed: bool = Field(
        True, description="each of the run's seeds pre-trains its own network (seeded "
        "pretrain.seed + the run's seed), so seeds measure the whole pipeline's spread; false: one "
        "network for every seed, which then varies the adaptation only")
    log_mlflow: bool = Field(True, description="the commands log params/metrics to tracking.uri "
                             "(default <runs_dir>/mlflow.db); a script only where it is told")

    _lr_range = _ordered("lr_end", "lr")


# the built-in strategies' own sections (adapt.replay, adapt.urma); each belongs to one
# StrategySpec (its settings)
class ReplayConfig(Section):
    memory_size: int | None = Field(None, ge=1, description="N_M; None = memory_fraction of pool")
    memory_fraction: float = Field(0.1, gt=0.0, le=1.0)
    ratio: tuple[int, int] = (4, 1)
    scene_memory_size: int = Field(0, ge=0, description="sequential: pseudo-labelled slots")

    @field_validator("ratio")
    @classmethod
    def _positive_ratio(cls, v: tuple[int, int]) -> tuple[int, int]:
        if min(v) < 1:
            raise ValueError(f"ratio new:memory {v[0]}:{v[1]} needs two positive numbers "
                             "(for no replay, use the finetune strategy)")
        return v

    def memory_batch_size(self, batch_size: int) -> int:
        """Replayed samples per batch of ``batch_size`` new ones; exact, or a ConfigError."""
        new, mem = self.ratio
        if (batch_size * mem) % new:
            raise ConfigError(
                f"adapt.replay.ratio {new}:{mem} with adapt.batch_size {batch_size} gives no "
                f"whole number of replayed samples per batch; choose batch_size a multiple of {new}"
            )
        return batch_size * mem // new


class UrmaConfig(Section):
    """The URMA baseline (strategies/urma.py): K auxiliary decoders on Dropout2d features, loss
    CE(confident self pseudo-labels) + lambda_ent·entropy + lambda_unc·Σ MSE(aux, main); SGD at
    ``lr`` (auxiliary decoders × ``aux_lr_mult``) with poly decay; best and last of ``epochs``."""

    epochs: int = Field(10, ge=1)
    aux_decoders: int = Field(4, ge=1)
    dropout: float = Field(0.5, ge=0.0, lt=1.0)
    lambda_ent: float = Field(1.0, ge=0.0)
    lambda_unc: float = Field(0.1, ge=0.0)
    aux_lr_mult: float = Field(10.0, gt=0.0)
    confident_top: float = Field(0.2, gt=0.0, le=1.0, description="kept fraction per class")
    lr: float = Field(1e-3, gt=0.0)
    poly_power: float = Field(0.9, ge=0.0, description="lr = lr·(1 − step/steps)^power")


class TentConfig(Section):
    """TENT (Wang et al., ICLR 2021, strategies/tent.py): minimise the entropy of the predictions
    of each arriving chunk, updating only the batch norms' affine parameters, with the chunk's
    own batch statistics. Defaults: the paper's ImageNet setting (SGD, momentum 0.9, lr 2.5e-4,
    one step per test batch)."""

    lr: float = Field(2.5e-4, gt=0.0)
    momentum: float = Field(0.9, ge=0.0, lt=1.0)
    steps: int = Field(1, ge=1, description="updates per chunk (the paper: 1, episodic off)")


class CottaConfig(Section):
    """CoTTA (Wang et al., CVPR 2022, strategies/cotta.py): a student trained on the pseudo-labels
    of an exponential-moving-average teacher, averaged over augmentations where the teacher is
    unsure, and a stochastic restore of weights to the source network. Defaults: the paper's
    CIFAR10-to-CIFAR10-C setting (Adam, lr 1e-3; EMA 0.999; restore 0.01; threshold 0.92;
    32 augmentations)."""

    lr: float = Field(1e-3, gt=0.0, description="Adam's learning rate")
    ema: float = Field(0.999, ge=0.0, lt=1.0, description="the teacher's EMA factor alpha")
    restore: float = Field(0.01, ge=0.0, le=1.0,
                           description="probability that a weight returns to its source value")
    threshold: float = Field(0.92, ge=0.0, le=1.0, description="the teacher's mean confidence on "
                             "a frame below which its label is averaged over augmentations")
    augmentations: int = Field(32, ge=1, description="augmented views averaged")
    steps: int = Field(1, ge=1, description="updates per chunk (the paper: 1)")


class AdaptConfig(Section):
    strategies: list[StrategyName] = ["finetune", "replay", "urma"]
    rounds: int | dict[str, int] = Field(
        default_factory=lambda: {"replay": 2},
        description="map-labelling rounds: one number for every strategy, or per strategy name "
        "(others: 1). Default: 2-Pred → 3-Pred for replay, one round of 2-FT, as in the paper",
    )
    epochs: int = Field(10, ge=1)
    batch_size: int = Field(8, ge=1)
    lr_start: float = Field(1e-6, ge=0.0)
    lr_max: float = Field(0.05, gt=0.0, description="the 1cycle peak; lr_start, lr_end ≤ it")
    lr_end: float = Field(1e-3, ge=0.0)
    warmup_fraction: float = Field(0.1, gt=0.0, lt=1.0)
    momentum: float = Field(0.9, ge=0.0, lt=1.0)
    weight_decay: float = Field(4e-5, ge=0.0)
    augment: AugmentConfig = AugmentConfig()
    # the sections of the strategies that have one (StrategySpec.settings)
    replay: ReplayConfig = ReplayConfig()
    urma: UrmaConfig = UrmaConfig()
    tent: TentConfig = TentConfig()
    cotta: CottaConfig = CottaConfig()
    plugin_args: dict[str, dict[str, Any]] = {}

    _warmup_below_peak = _ordered("lr_start", "lr_max")
    _end_below_peak = _ordered("lr_end", "lr_max")

    @field_validator("rounds")
    @classmethod
    def _positive_rounds(cls, v):
        values = v.values() if isinstance(v, dict) else [v]
        if any(n < 1 for n in values):
            raise ValueError(f"rounds must be at least 1, got {v}")
        return v

    def rounds_of(self, strategy: str) -> int:
        return self.rounds if isinstance(self.rounds, int) else self.rounds.get(strategy, 1)

    @model_serializer(mode="wrap")
    def _leave_out_unused_sections(self, handler):
        return _without_defaults(self, handler(self), ("tent", "cotta"))


class OnlineConfig(Section):
    """``protocol: online``: each scene's adaptation frames arrive in trajectory order, ``chunk``
    at a time; the network predicts a chunk (scored: the prequential accuracy), the frames and
    their predictions are fused in the scene's maps, then the strategy adapts for ``steps``
    steps (map strategies: on the maps' pseudo-labels of the frames seen so far; test-time
    adaptation: on the chunk). Not from the paper, which adapts offline: ``chunk`` and ``steps``
    are this benchmark's choices, fixed before any online result; ``lr`` follows the offline
    recipe (docs/online.md says why it is not the first choice, 0.01)."""

    strategies: list[StrategyName] = Field(
        ["frozen", "tent", "cotta", "finetune", "replay"], description="the strategies of an "
        "online run (adapt.strategies are the offline protocols'): frozen (no adaptation), the "
        "test-time adaptation baselines tent and cotta, and the map strategies")
    chunk: int = Field(12, ge=1, description="frames per chunk (K)")
    steps: int = Field(4, ge=1, description="SGD steps of a map strategy after each chunk")
    lr: float | None = Field(
        None, gt=0.0, description="a map strategy's constant learning rate online; None = "
        "adapt.lr_end, the rate the offline 1cycle ends at (an online network is scored at "
        "every step, as the offline one is at its last)")
    scenes: Literal["independent", "sequential"] = Field(
        "independent", description="independent: each scene starts from the pre-trained "
        "network; sequential: from the network the previous scene ended with")

class TrackingConfig(Section):
    uri: str | None = Field(None, description="None = the project's store, <runs_dir>/mlflow.db")
    experiment: Name | None = None


class ExecutorConfig(Section):
    """Where the jobs run. Not part of the run's identity: the numbers do not depend on it, only
    on the threads of each job (``cpus_per_job``, the same for every executor)."""

    kind: Literal["local", "ray"] = Field(
        "local", description="local: on this machine (``workers`` side by side); ray: Ray tasks")
    address: str | None = Field(
        None, description="Ray cluster: auto, HOST:PORT, or None = start one on this machine")
    cpus_per_job: int = Field(1, ge=1, description="CPU cores (torch threads) of each job")
    workers: int | None = Field(
        None, ge=1, description="local: jobs side by side, each in a worker process; None = one "
        "per cpus_per_job cores on the CPU (at most as many as memory_per_job_gb fit in the "
        "available memory), 1 on CUDA; 1 = one after another in this process")
    memory_per_job_gb: float = Field(
        3.0, gt=0, description="local: the memory a worker may need (a default job peaks at "
        "~2.3 GB); bounds the default number of workers")
    gpus_per_job: float = Field(0.0, ge=0.0, description="GPUs of each job (Ray assigns them)")
    max_retries: int = Field(2, ge=0, description="reruns of a job whose worker process died")
    on_error: Literal["stop", "continue"] = Field(
        "stop", description="a job that raised: stop the run, or run every job that does not "
        "depend on it, then stop")
    wait_timeout_s: float = Field(
        30.0, gt=0, description="the longest wait for another process to answer: the Ray "
        "cluster at ``address``, the MLflow server of ``tracking.uri`` (each call, its retries "
        "included); then one line says what to try")


# sections that say how a run is executed, not what it computes
EXECUTION_SECTIONS = ("executor",)


def identity(config: dict[str, Any]) -> dict[str, Any]:
    """Of a config's dump (a saved config.yaml too), what the run computes: all but how it is
    executed and, offline, ``online.*`` (a preset may hold both protocols' settings)."""
    unused = () if config.get("protocol") == "online" else ("online",)
    return {k: v for k, v in config.items() if k not in EXECUTION_SECTIONS and k not in unused}


class Config(Section):
    name: Name = "synthetic"
    seeds: Annotated[list[Seed], AfterValidator(_no_duplicates)] = Field(
        [0], min_length=1, description="every job runs once per seed")
    device: str = "auto"
    protocol: Literal["independent", "sequential", "online"] = "independent"
    runs_dir: str = "runs"
    results_dir: str = "results"
    data: DataConfig = DataConfig()
    synthetic: SyntheticConfig = SyntheticConfig()
    mapping: MappingConfig = MappingConfig()
    model: ModelConfig = ModelConfig()
    pretrain: PretrainConfig = PretrainConfig()
    adapt: AdaptConfig = AdaptConfig()
    online: OnlineConfig = OnlineConfig()
    tracking: TrackingConfig = TrackingConfig()
    executor: ExecutorConfig = ExecutorConfig()

    @model_serializer(mode="wrap")
    def _leave_out_unused_sections(self, handler):
        return _without_defaults(self, handler(self), ("online",))

    @property
    def strategies(self) -> tuple[str, list[str]]:
        """The key that names the run's strategies, and their names: ``online.strategies`` in
        the online protocol, else ``adapt.strategies``."""
        if self.protocol == "online":
            return "online.strategies", list(self.online.strategies)
        return "adapt.strategies", list(self.adapt.strategies)

    @property
    def chained(self) -> bool:
        """Whether scene k starts from the network scene k−1 ended with: the sequential
        protocol, or the online one with ``online.scenes: sequential``."""
        return self.protocol == "sequential" or (
            self.protocol == "online" and self.online.scenes == "sequential")

    def to_dict(self) -> dict[str, Any]:
        return self.model_dump(mode="json")

    def identity(self) -> dict[str, Any]:
        """What the run computes: :func:`identity` of its dump."""
        return identity(self.to_dict())

    def hash(self, *sections: str) -> str:
        """Short content hash of the named sections (all but the execution ones when none):
        cache keys, job records."""
        d = self.identity()
        if sections:
            d = self.to_dict()
            d = {s: d[s] for s in sections}
        blob = json.dumps(d, sort_keys=True).encode()
        return hashlib.sha256(blob).hexdigest()[:12]


def _set_path(tree: dict, dotted: str, value: Any) -> None:
    keys = dotted.split(".")
    node = tree
    for k in keys[:-1]:
        node = node.setdefault(k, {})
        if not isinstance(node, dict):
            raise ConfigError(f"override {dotted!r}: {k!r} is not a section")
    node[keys[-1]] = value


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """``["adapt.epochs=3", "data.scenes=[scene0000]"]`` → nested dict (values parsed as YAML)."""
    out: dict[str, Any] = {}
    quote = 'quote the whole override, e.g. "data.scenes=[scene0000, scene0001]"'
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            hint = f"; a list split by the shell? {quote}" if item.rstrip().endswith(("]", "}")) \
                else ""
            raise ConfigError(f"override {item!r} must look like key.sub=value{hint}")
        try:
            value = yaml.safe_load(raw) if raw.strip() else None
        except yaml.YAMLError as e:
            problem = getattr(e, "problem", None) or str(e).splitlines()[0]
            raise ConfigError(f"override {item!r}: the value is not valid YAML ({problem}); "
                              f"{quote}") from None
        _set_path(out, key.strip(), value)
    return out


def _merge(base: dict, extra: dict) -> dict:
    out = dict(base)
    for k, v in extra.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _section_model(loc: tuple) -> type[BaseModel]:
    model: type[BaseModel] = Config
    for part in loc:
        field = model.model_fields.get(str(part))
        ann = getattr(field, "annotation", None)
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            model = ann
        else:
            break
    return model


RENAMED = {"synthetic.domain_shift": "synthetic.shift.<factor> (materials, illumination, "
                                     "view_dependent, sensor, viewpoint, clutter)"}


def _format_error(err: ValidationError, source: str) -> str:
    """One line: every problem, each naming its key."""
    problems = []
    for e in err.errors():
        # a union's branches add their type to the location (list[...], literal[...])
        parts = [p for p in e["loc"] if not (isinstance(p, str) and "[" in p)]
        loc = tuple(p for p in parts if not isinstance(p, int))
        key = ".".join(str(p) for p in parts) or "<root>"
        if e["type"] == "extra_forbidden":
            valid = ", ".join(_section_model(loc[:-1]).model_fields)
            moved = RENAMED.get(key)
            problems.append(f"unknown key {key!r}; " + (
                f"it is now {moved}" if moved else f"valid keys here: {valid}"))
        else:
            got = e.get("input")
            shown = "" if isinstance(got, dict) else f" (got {got!r})"
            msg = e["msg"].removeprefix("Value error, ")
            problems.append(f"{key}: {msg}{shown}" if parts else msg)  # a check of several keys
    return f"invalid config {source}: " + "; ".join(problems)


def preset_names() -> list[str]:
    """The presets shipped in the package (``configs/<name>.yaml``), by name."""
    folder = files("scenecl") / "configs"
    return sorted(f.name[: -len(".yaml")] for f in folder.iterdir() if f.name.endswith(".yaml"))


def _preset(name: str):
    if name not in preset_names():
        raise ConfigError(
            f"config {name!r}: no such file and no preset of that name; give a YAML file or a "
            f"preset: {', '.join(preset_names())}"
        )
    return files("scenecl") / "configs" / f"{name}.yaml"


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> Config:
    """Load a YAML file or a preset by name (``smoke``; the defaults when ``path`` is None)
    and apply CLI overrides."""
    raw: dict[str, Any] = {}
    source = "<defaults>"
    if path is not None:
        source = str(path)
        file = Path(path)
        if not file.is_file():  # not a file: a preset name (``--config smoke``)
            file = _preset(source)
            source = f"{source} ({file})"
        try:
            text = file.read_text()
        except OSError as e:
            raise ConfigError(f"cannot read config {path}: {e.strerror}") from None
        try:
            raw = yaml.safe_load(text) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"config {path} is not valid YAML: {e}") from None
        if not isinstance(raw, dict):
            raise ConfigError(f"config {path} must be a mapping of keys to values")
    if overrides:
        raw = _merge(raw, parse_overrides(overrides))
        shown = (o if o.isprintable() else repr(o) for o in overrides)  # the message: one line
        source += " (with overrides " + " ".join(shown) + ")"
    try:
        return Config.model_validate(raw)
    except ValidationError as e:
        raise ConfigError(_format_error(e, source)) from None


def save_config(cfg: Config, path: str | Path) -> None:
    """Write the fully resolved config (what a run actually used)."""
    write_text_atomic(path, yaml.safe_dump(cfg.to_dict(), sort_keys=False))
