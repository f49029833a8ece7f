"""Settings of ``score recon`` and ``score gen``: one definition of every default and every check.

The CLI reads its option defaults from these dataclasses and calls ``validate()`` once; the scoring
functions call it too (for Python callers), so a check is written here only. Mistakes raise
:class:`~gem3d_bench.errors.UserError` naming the option and the value received.

Kept free of heavy imports: the CLI imports it to build its options.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from ..errors import UserError
from ..geometry.normalize import FRAMES

PRED_FRAMES = (*FRAMES, "raw")
EMD_CHOICES = ("none", "approx", "exact", "approx_f32")  # approx_f32: float32 weights (metrics.emd_f32)
EMD_ORDER_CHOICES = ("pointflow", "sample_ref_triangle")  # the same tuple as metrics.generative.EMD_ORDERS
CHAMFER_CHOICES = ("pointflow", "onet_l1", "3ds2vs")  # the same tuple as metrics.chamfer.CONVENTIONS
NORMALIZE_MODES = ("none", "unit_cube", "sym_unit_cube", "unit_sphere")
FEATURE_CHOICES = ("default", "pointbert", "pointe")
SAMPLING_CHOICES = ("uniform", "fps")  # random area-weighted samples, or FPS of a dense uniform sample
FPS_OVERSAMPLE = 2  # score recon --sampling fps: FPS of ``points`` from a uniform sample of 2x as many
DEFAULT_BOOTSTRAP = 1000  # replicates of every confidence interval (metrics.bootstrap)
EMD_POINTS = 2048  # FPS points per side for EMD in score recon


def default(cls, name: str):
    """The default of field ``name`` of dataclass ``cls`` (for CLI option defaults)."""
    f = cls.__dataclass_fields__[name]
    assert f.default is not dataclasses.MISSING, name
    return f.default


def _choice(value, option: str, choices) -> None:
    if value not in choices:
        raise UserError(f"{option} must be one of {', '.join(choices)}, got {value!r}")


def _bootstrap(value) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise UserError(f"--bootstrap must be an integer >= 0 (0: no confidence intervals), got {value!r}")


def _device(value) -> str | None:
    """The device of ``--device`` in the one vocabulary of :mod:`gem3d_bench.common.device`, resolved
    (``auto`` → ``cuda`` or ``cpu``); None stays None (the CPU kernels, not torch on the CPU)."""
    if value is None:
        return None
    from ..common.device import check_device, pick_device

    text = check_device(value)  # vocabulary first, without importing torch
    if text == "cpu":
        return text
    return str(pick_device(text))  # imports torch: a CUDA request without CUDA is a UserError here


@dataclass
class ReconConfig:
    """``score recon`` settings; see :mod:`gem3d_bench.scoring.recon` for the protocol."""

    pred: str
    ref: str
    points: int = 100_000
    eval_frame: str = "sym_unit_cube"
    pred_frame: str | None = None  # None = the dataset's frame
    fscore_threshold: float | None = None  # None = metrics.fscore.PAPER_THRESHOLD x eval half extent
    iou_resolution: int = 256
    emd: str = "none"
    seed: int = 0
    method: str | None = None
    categories: list[str] | None = None
    splits: list[str] | None = None
    match: str | None = None  # a regex with a named group ``id`` replacing the naming rules
    min_coverage: float = 0.5  # share of selected references that must have a file, else UserError
    protocol: str | None = None  # a preset of scoring.protocols (applied by the CLI / apply_protocol)
    sampling: str = "uniform"  # surface samples: uniform, or fps (FPS of a uniform sample of FPS_OVERSAMPLE x)
    bootstrap: int = DEFAULT_BOOTSTRAP  # replicates of the CIs of the means over shapes (0: none)
    device: str | None = None  # auto | cpu | cuda | cuda:I: nearest neighbours in torch there; None = CPU kernels
    scope_note: str | None = None  # where splits / categories came from when taken from reconstruct.json
    protocol_overrides: list[str] = field(default_factory=list)  # explicit settings that differ from the preset

    def validate(self) -> None:
        from .predictions import compile_match_pattern
        from .protocols import get_protocol

        get_protocol(self.protocol, "recon")
        _choice(self.sampling, "--sampling", SAMPLING_CHOICES)
        _bootstrap(self.bootstrap)
        self.device = _device(self.device)

        if self.emd is None:  # Python callers may say None for "none"
            self.emd = "none"
        _choice(self.eval_frame, "--eval-frame", tuple(FRAMES))
        if self.pred_frame is not None:
            _choice(self.pred_frame, "--pred-frame", PRED_FRAMES)
        if isinstance(self.points, bool) or not isinstance(self.points, int) or self.points < 1:
            raise UserError(f"--points must be a positive integer, got {self.points!r}")
        _choice(self.emd, "--emd", EMD_CHOICES)
        if self.fscore_threshold is not None and not self.fscore_threshold > 0:
            raise UserError(f"--fscore-threshold must be positive, got {self.fscore_threshold!r}")
        if not 1 <= int(self.iou_resolution) <= 1024:
            raise UserError(f"--iou-resolution must be in [1, 1024], got {self.iou_resolution!r}")
        if isinstance(self.min_coverage, bool) or not isinstance(self.min_coverage, (int, float)) \
                or not 0.0 <= self.min_coverage <= 1.0:
            raise UserError(f"--min-coverage must be a number in [0, 1], got {self.min_coverage!r}")
        compile_match_pattern(self.match)
        if not Path(self.pred).is_dir():
            raise UserError(f"--pred must be a folder of predictions, got {str(self.pred)!r} (not a folder)")

    @property
    def eval_half_extent(self) -> float:
        return FRAMES[self.eval_frame]

    @property
    def paper_threshold(self) -> float:
        """The paper's F-score threshold expressed in the evaluation frame."""
        from ..metrics.fscore import PAPER_THRESHOLD

        return PAPER_THRESHOLD * self.eval_half_extent  # PAPER_THRESHOLD is given for half extent 1

    @property
    def threshold(self) -> float:
        return self.fscore_threshold if self.fscore_threshold is not None else self.paper_threshold


@dataclass
class GenConfig:
    """``score gen`` settings; see :mod:`gem3d_bench.scoring.gen` for the protocol."""

    samples: Path
    ref: Path | None
    categories: list[str]
    split: str | None = "test"
    chamfer: str = "pointflow"
    emd: str = "approx"
    emd_order: str = "pointflow"  # approx-EMD argument order, see metrics.generative
    features: str = "default"
    pointbert_ckpt: str | None = None
    normalize: str = "unit_cube"
    method: str | None = None
    seed: int = 0
    dense_points: int | None = None  # None: the dataset's surface stage setting, else 100k
    feature_cache: Path | None = None
    with_1nna: bool = True
    kid_subsets: int = 100
    kid_subset_size: int = 1000
    kid_strict: bool = False  # refuse (like torch-fidelity) when a set is smaller than kid_subset_size
    prd_enforce_balance: bool = False  # refuse (like the PRD reference) samples and references of unequal count
    device: str | None = None  # auto | cpu | cuda | cuda:I for the pairwise Chamfer matrices; None = CPU kernels
    protocol: str | None = None  # a preset of scoring.protocols (applied by the CLI / apply_protocol)
    points: int | None = None  # points per cloud (None: the references' count); references are reduced to it
    sampling: str = "fps"  # how clouds are reduced to ``points``: fps, or uniform (random subset / samples)
    bootstrap: int = DEFAULT_BOOTSTRAP  # replicates of the set metrics' CIs (0: none)
    reference_floor: str | None = None  # a second reference split scored as if it were the samples
    emd_search: str = "pruned"  # pruned (exact nearest neighbours, no matrices) | brute (full matrices: EMD CIs)
    pointe_ckpt: str | None = None
    protocol_overrides: list[str] = field(default_factory=list)  # explicit settings that differ from the preset
    log: object = field(default=None, repr=False)

    def validate(self) -> None:
        from .protocols import get_protocol

        get_protocol(self.protocol, "gen")
        _choice(self.sampling, "--sampling", SAMPLING_CHOICES)
        _choice(self.emd_search, "--emd-search", ("pruned", "brute"))
        _bootstrap(self.bootstrap)
        if self.points is not None and (isinstance(self.points, bool) or not isinstance(self.points, int)
                                        or self.points < 1):
            raise UserError(f"--points must be a positive integer, got {self.points!r}")
        if self.reference_floor is not None and self.reference_floor == self.split:
            raise UserError(f"--reference-floor must name another split than --split {self.split!r} "
                            f"(e.g. train), got {self.reference_floor!r}")
        self.samples = Path(self.samples)
        # the hyphenated spelling of earlier versions is accepted; results always say unit_cube
        self.normalize = str(self.normalize).replace("-", "_")
        _choice(self.normalize, "--normalize", NORMALIZE_MODES)
        _choice(self.emd, "--emd", EMD_CHOICES)
        _choice(self.emd_order, "--emd-order", EMD_ORDER_CHOICES)
        _choice(self.chamfer, "--chamfer", CHAMFER_CHOICES)
        _choice(self.features, "--features", FEATURE_CHOICES)
        if self.features == "pointbert" and not self.pointbert_ckpt:
            raise UserError("--features pointbert needs --pointbert-ckpt PATH (weights are never downloaded)")
        if self.features == "pointe" and not self.pointe_ckpt:
            raise UserError("--features pointe needs --pointe-ckpt PATH (Point-E's pointnet checkpoint; weights are "
                            "never downloaded)")
        if not self.categories:
            raise UserError("no category given (--category chair[,table] or 'all')")
        if self.dense_points is not None and self.dense_points < 1:
            raise UserError(f"--dense-points must be a positive integer, got {self.dense_points!r}")
        if isinstance(self.kid_subsets, bool) or not isinstance(self.kid_subsets, int) or self.kid_subsets < 1:
            raise UserError(f"--kid-subsets must be a positive integer, got {self.kid_subsets!r}")
        if isinstance(self.kid_subset_size, bool) or not isinstance(self.kid_subset_size, int) \
                or self.kid_subset_size < 2:
            raise UserError(f"--kid-subset-size must be an integer >= 2, got {self.kid_subset_size!r}")
        self.device = _device(self.device)

    def as_dict(self) -> dict:
        """The settings as JSON-able values (paths as strings, without the log callback)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "log"}
        return {k: str(v) if isinstance(v, Path) else v for k, v in d.items()}
