"""Model configuration: network sizes, variant and loss weights, embedding a DataConfig.

``ModelConfig`` is everything a checkpoint needs to rebuild a network (with its anchors). Named
presets live in ``MODEL_PRESETS``; each embeds the DataConfig preset of the same name
(``tiny`` uses the ``small`` data preset with fewer channels and points, for CPU training).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from stopnet.config import MAX_FOV_M, DataConfig, check_bool, check_float, check_int, data_preset
from stopnet.errors import ConfigError

VARIANTS = ("T", "O", "TO")
REGRESSION_LOSSES = ("l2", "nll")
# What a config may say (see stopnet.config): far beyond the paper's sizes, short of absurd.
MAX_CHANNELS = 8192
MAX_STAGES = 8
MAX_BLOCKS = 64  # BasicBlocks per stage
MAX_STRIDE = 8
MAX_POINTS_PER_SIDE = 64  # the paper: 8
MAX_PATCH_SIZE = 101  # the paper: 11
MAX_ANCHORS = 1024  # the paper: 16
MAX_LOSS_WEIGHT = 1e6


@dataclass(frozen=True)
class ModelConfig:
    """Network sizes, training variant and loss weights.

    Attributes:
        data: the DataConfig the model reads and predicts (FOV, grids, history, future).
        variant: "T" trajectory losses only (M_T), "O" occupancy only (M_O), "TO" both + consistency (M_TO).
        points_per_side: agent boxes are sampled with points_per_side x points_per_side interior points.
        road_point_spacing_m: StopNet's sparse input resamples every road polyline to points this far
            apart [m] (``stopnet.model.points.densify_roads``); None keeps the scene's road points (the
            simulator's are 2 m apart, coarser than small pillars). The raster baseline always draws
            its roads every half cell.
        pillar_channels: width of the per-point FC (Linear -> BatchNorm -> ReLU) and of the pillar map.
        backbone_channels: channels of each ResNet stage.
        backbone_blocks: BasicBlocks per stage (torchvision style, e.g. (2, 2, 2)).
        backbone_strides: stride of each stage's first block.
        decoder_channels: channels of the scene feature map at the occupancy resolution.
        occupancy_hidden: channels of the occupancy head's shared layers.
        patch_size: the trajectory decoder's per-agent patch is patch_size x patch_size samples.
        patch_spacing_m: distance between patch samples [m] (the patch is rotated to the agent heading).
        traj_hidden: hidden width of the per-agent MLP before MultiPathHead.
        num_anchors: K anchors (trajectory modes).
        agent_state_in_head: concatenate the agent's current state (agent frame) to its patch features.
        agent_history_in_head: also concatenate an embedding of the agent's whole history in its own
            frame (``stopnet.baselines.decoder.StateEmbedding``, the agent-centric baselines' own-state
            embedding) to its patch features. Not in the paper, whose decoder reads the patch only;
            the scene context still comes from the whole-scene encoder alone.
        lambda_o, lambda_s, lambda_r, lambda_c: loss weights (occupancy, anchor softmax, regression,
            consistency); the paper's defaults.
        regression_loss: "l2" (squared L2 in the assigned anchor, the paper) or "nll" (Gaussian NLL).
        consistency_softness_m: edge softness of the soft box rendering in the consistency loss [m].
        occupancy_class_weights: a weight per occupancy class on its cross entropy (in L_o and L_c),
            or () for 1 everywhere. A class weight scales that channel's gradient, not its optimum
            (the minimiser of a weighted BCE is still the cell's probability), so a rare class (a few
            pedestrian cells among 10^4) learns faster without inflated probabilities.
        occupancy_reads_modes: the occupancy head also reads the trajectory head's modes, as the
            expected density of agent centres per class and step (``stopnet.model.render.mode_density``,
            C x T more input channels of its first conv; gradients stop at the modes). Not in the
            paper: its occupancy decoder sees only the scene features, and the one of our ``crowd``
            model did not carry vehicles' occupancy as far as they drive although its trajectory head
            did (docs/training.md, "Why the vehicle channel is weak"). Needs variant "TO".
    """

    data: DataConfig = field(default_factory=DataConfig)
    variant: str = "TO"
    points_per_side: int = 8
    road_point_spacing_m: float | None = None  # [m]
    pillar_channels: int = 64
    backbone_channels: tuple[int, ...] = (64, 128, 256)
    backbone_blocks: tuple[int, ...] = (2, 2, 2)
    backbone_strides: tuple[int, ...] = (1, 2, 2)
    decoder_channels: int = 32
    occupancy_hidden: int = 32
    patch_size: int = 11
    patch_spacing_m: float = 1.0  # [m]
    traj_hidden: int = 128
    num_anchors: int = 16
    agent_state_in_head: bool = True
    agent_history_in_head: bool = False
    lambda_o: float = 100.0
    lambda_s: float = 1.0
    lambda_r: float = 0.16
    lambda_c: float = 10.0
    regression_loss: str = "l2"
    consistency_softness_m: float = 0.2  # [m]
    occupancy_class_weights: tuple[float, ...] = ()
    occupancy_reads_modes: bool = False

    def __post_init__(self) -> None:
        own = "ModelConfig"
        if not isinstance(self.data, DataConfig):
            raise ConfigError(f"{own}.data must be a DataConfig, got {type(self.data).__name__}")
        if self.variant not in VARIANTS:
            raise ConfigError(f"{own}.variant must be one of {VARIANTS}, got {self.variant!r}")
        if self.regression_loss not in REGRESSION_LOSSES:
            raise ConfigError(f"{own}.regression_loss must be one of {REGRESSION_LOSSES}, got {self.regression_loss!r}")
        stages = (self.backbone_channels, self.backbone_blocks, self.backbone_strides)
        n = len(self.backbone_channels) if isinstance(self.backbone_channels, tuple) else -1
        if not 1 <= n <= MAX_STAGES or any(not isinstance(t, tuple) or len(t) != n for t in stages):
            raise ConfigError(
                f"{own}.backbone_channels, backbone_blocks and backbone_strides must be tuples of equal length "
                f"1 to {MAX_STAGES}, got {self.backbone_channels}, {self.backbone_blocks}, {self.backbone_strides}"[
                    :400
                ]
            )
        for c in self.backbone_channels:
            check_int(own, "backbone_channels", c, 1, MAX_CHANNELS)
        for b in self.backbone_blocks:
            check_int(own, "backbone_blocks", b, 1, MAX_BLOCKS)
        for st in self.backbone_strides:
            check_int(own, "backbone_strides", st, 1, MAX_STRIDE)
        for name in ("pillar_channels", "decoder_channels", "occupancy_hidden", "traj_hidden"):
            check_int(own, name, getattr(self, name), 1, MAX_CHANNELS)
        check_int(own, "points_per_side", self.points_per_side, 1, MAX_POINTS_PER_SIDE)
        check_int(own, "patch_size", self.patch_size, 1, MAX_PATCH_SIZE)
        check_int(own, "num_anchors", self.num_anchors, 1, MAX_ANCHORS)
        check_float(own, "patch_spacing_m", self.patch_spacing_m, 0.0, MAX_FOV_M)
        check_float(own, "consistency_softness_m", self.consistency_softness_m, 0.0, MAX_FOV_M)
        if self.road_point_spacing_m is not None:
            check_float(own, "road_point_spacing_m", self.road_point_spacing_m, 0.0, MAX_FOV_M)
        for name in ("lambda_o", "lambda_s", "lambda_r", "lambda_c"):
            check_float(own, name, getattr(self, name), 0.0, MAX_LOSS_WEIGHT, lo_open=False)
        check_bool(own, "agent_state_in_head", self.agent_state_in_head)
        check_bool(own, "agent_history_in_head", self.agent_history_in_head)
        check_bool(own, "occupancy_reads_modes", self.occupancy_reads_modes)
        if self.occupancy_reads_modes and self.variant != "TO":
            raise ConfigError(f"{own}.occupancy_reads_modes needs variant 'TO' (both heads), got {self.variant!r}")
        weights = self.occupancy_class_weights
        if not isinstance(weights, tuple) or len(weights) not in (0, self.data.num_occupancy_classes):
            raise ConfigError(
                f"{own}.occupancy_class_weights must be () or a tuple of one weight per occupancy class "
                f"({self.data.num_occupancy_classes}: {', '.join(self.data.occupancy_class_names)}), got {weights!r}"[
                    :300
                ]
            )
        for w in weights:
            check_float(own, "occupancy_class_weights", w, 0.0, MAX_LOSS_WEIGHT, lo_open=False)

    @property
    def predicts_trajectories(self) -> bool:
        return "T" in self.variant

    @property
    def predicts_occupancy(self) -> bool:
        return "O" in self.variant

    def replace(self, **changes) -> ModelConfig:
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["data"] = self.data.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> ModelConfig:
        if not isinstance(d, dict) or not isinstance(d.get("data"), dict):
            raise ConfigError(f"ModelConfig.from_dict needs a dict with a 'data' dict, got {type(d).__name__}")
        d = dict(d)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ConfigError(f"ModelConfig.from_dict: unknown fields {sorted(unknown)}")
        d["data"] = DataConfig.from_dict(d["data"])
        for name in ("backbone_channels", "backbone_blocks", "backbone_strides", "occupancy_class_weights"):
            if name in d:
                try:
                    d[name] = tuple(d[name])
                except TypeError:
                    raise ConfigError(f"ModelConfig.{name} must be a list of numbers, got {d[name]!r}"[:300]) from None
        return cls(**d)


_TINY = ModelConfig(
    data=data_preset("small"),
    points_per_side=4,
    pillar_channels=32,
    backbone_channels=(32, 48, 64),
    backbone_blocks=(1, 1, 1),
    decoder_channels=24,
    occupancy_hidden=16,
    patch_spacing_m=1.6,
    traj_hidden=96,
    agent_history_in_head=True,
)

MODEL_PRESETS: dict[str, ModelConfig] = {
    # The paper: 160 m FOV, 80 x 80 pillars, 400 x 400 x 10 occupancy, 8 x 8 points per box, its
    # patch-only trajectory decoder. The CPU presets below also embed each agent's own history in the
    # decoder (agent_history_in_head; Table I, M_TO after 480 s: minADE6 0.91 -> 0.47, docs/training.md).
    "paper": ModelConfig(data=data_preset("paper")),
    # CPU-friendly: 80 m FOV, 40 x 40 pillars, 100 x 100 occupancy, narrower network.
    "small": ModelConfig(
        data=data_preset("small"),
        points_per_side=8,
        pillar_channels=32,
        backbone_channels=(32, 64, 96),
        decoder_channels=32,
        occupancy_hidden=32,
        patch_spacing_m=1.6,
        traj_hidden=128,
        agent_history_in_head=True,
    ),
    # Smaller still, for training on a shared 2-core CPU in ~20 minutes (small data preset, 4 x 4 points).
    "tiny": _TINY,
    # The next `crowd` model (bench/crowd_train.sh): `tiny` with the pedestrian cross entropy weighted x5
    # (docs/training.md: held-out pedestrian AUC at 3 s 0.27 -> 0.48 after 1,500 steps).
    # Its decoder is the patch-only one, as the bundled `crowd` model was trained (bench/crowd_train.sh);
    # a 4,000-step fine-tune of that model with the history embedding did not help (docs/training.md).
    "crowd": _TINY.replace(occupancy_class_weights=(1.0, 5.0), agent_history_in_head=False),
    # The bundled `crowd` model: `crowd` whose occupancy head also reads the trajectory modes, grown
    # from the `crowd` fine-tune (bench/crowd_train.sh; docs/training.md: vehicle AUC at 3 s 0.81 -> 0.87).
    "crowd_modes": _TINY.replace(
        occupancy_class_weights=(1.0, 5.0), agent_history_in_head=False, occupancy_reads_modes=True
    ),
    # ETH/UCY: 8 observed / 12 predicted at 2.5 Hz, 40 m FOV, pedestrians only, K = 20.
    "eth_ucy": ModelConfig(
        data=data_preset("eth_ucy"),
        points_per_side=4,
        pillar_channels=32,
        backbone_channels=(32, 64, 96),
        decoder_channels=32,
        occupancy_hidden=16,
        patch_spacing_m=0.8,
        traj_hidden=128,
        num_anchors=20,
        agent_history_in_head=True,
    ),
}


def model_preset(name: str, **overrides) -> ModelConfig:
    """Return the named ModelConfig preset (with optional field overrides, e.g. ``variant="T"``)."""
    try:
        cfg = MODEL_PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown model preset {name!r}; choose one of {sorted(MODEL_PRESETS)}") from None
    return cfg.replace(**overrides) if overrides else cfg
