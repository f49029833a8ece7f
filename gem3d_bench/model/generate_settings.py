"""The settings of ``sample`` and ``reconstruct``: one frozen dataclass each, defaults written once.

The CLI reads its option defaults from these classes and the Python API builds them from keyword
arguments, so both check the same rules before any work starts. A bad value is a
:class:`~gem3d_bench.common.errors.UserError` naming the option and the value (one line, exit 2 in the CLI).
This module imports no torch: the CLI imports it to build its options.
"""
from __future__ import annotations

import dataclasses
import numbers
from collections import Counter
from dataclasses import dataclass

from ..common.device import check_device
from ..common.errors import UserError

MAX_NUM = 1_000_000  # skeletons per `sample` run; more is a typo (and once built a seed list of that size)
MAX_SEED = 2**63 - 1  # seeds feed derive_seed and torch generators: non-negative int64
SEEDS_LISTED = 100_000  # samples.json lists the seeds up to this many; a longer range is recorded as [start, stop)
MESHING = ("default", "released", "cpu")  # today's rule (meshing.py) | the released scripts' (meshing_released.py)
# | today's mesh in fewer radius evaluations (meshing_cpu.py)
CANDIDATES = ("3", "exact")  # the meshing's candidate rule: the released 3 smallest bounds | also every medial point
# whose bound is below that 3-candidate value (meshing.py exact=True; issue 21; --meshing default only)
SKELETONS = ("predicted", "stored")  # reconstruct: the skeleton predictor's | the dataset's extracted medial points
RESOLUTION_RANGE = (8, 1024)  # marching-cubes grid: below 8 nothing is resolved, 1024³ is already 4 GiB of field
MAX_PER_SKELETON = 10_000

# option names where the Python keyword has no CLI spelling of its own
_OPTION = {"num_surface": "num_surface", "categories": "--category"}


def option_name(field: str) -> str:
    """The CLI spelling of a settings field (``per_skeleton`` → ``--per-skeleton``)."""
    return _OPTION.get(field, "--" + field.replace("_", "-"))


def _int(obj, field: str, lo: int, hi: int | None = None, *, optional: bool = False) -> None:
    """Check (and normalise numpy integers of) integer field ``field`` of frozen ``obj`` in [lo, hi]."""
    v = getattr(obj, field)
    if v is None and optional:
        return
    opt = option_name(field)
    if isinstance(v, bool) or not isinstance(v, numbers.Integral):
        raise UserError(f"{opt} must be an integer, got {v!r}")
    v = int(v)
    if v < lo or (hi is not None and v > hi):
        rng = f"between {lo:,} and {hi:,}" if hi is not None else f">= {lo}"
        raise UserError(f"{opt} must be {rng}, got {v}")
    object.__setattr__(obj, field, v)


def _choice(obj, field: str, allowed: tuple[str, ...]) -> None:
    v = getattr(obj, field)
    if v not in allowed:
        raise UserError(f"{option_name(field)} must be one of {', '.join(allowed)}, got {v!r}")


def _candidates(obj) -> None:
    """``candidates`` is one of CANDIDATES (an int 3 reads as "3"); "exact" needs ``meshing`` "default"."""
    v = obj.candidates
    if isinstance(v, numbers.Integral) and not isinstance(v, bool):
        v = str(int(v))
    object.__setattr__(obj, "candidates", v)
    _choice(obj, "candidates", CANDIDATES)
    if v == "exact" and obj.meshing != "default":
        raise UserError(f"--candidates exact works with --meshing default only, got --meshing {obj.meshing}")


def _device(obj) -> None:
    object.__setattr__(obj, "device", check_device(obj.device))


def _seed_tuple(seeds) -> tuple[int, ...]:
    if isinstance(seeds, (str, bytes)) or not hasattr(seeds, "__len__"):
        raise UserError(f"--seeds must be a list of integers, got {seeds!r}")
    if len(seeds) > MAX_NUM:  # checked before converting: never walk a huge sequence
        raise UserError(f"--seeds lists {len(seeds):,} seeds; at most {MAX_NUM:,} per run")
    out = []
    for s in seeds:
        if isinstance(s, bool) or not isinstance(s, numbers.Integral) or not 0 <= int(s) <= MAX_SEED:
            raise UserError(f"--seeds must be integers between 0 and 2**63-1, got {s!r}")
        out.append(int(s))
    if not out:
        raise UserError("--seeds lists no seed")
    if len(set(out)) != len(out):
        dup = sorted(s for s, n in Counter(out).items() if n > 1)[:5]
        raise UserError(f"--seeds lists a seed more than once ({dup}): each seed names one set of files")
    return tuple(out)


@dataclass(frozen=True)
class SampleSettings:
    """What ``sample`` generates. ``seeds`` (explicit skeleton seeds) overrides ``seed``/``num``."""

    num: int = 1
    seed: int = 0
    seeds: tuple[int, ...] | None = None
    per_skeleton: int = 1
    num_points: int = 2048
    skeleton_steps: int = 100
    latent_steps: int = 50
    resolution: int = 128
    bound_dirs: int = 1000
    batch_size: int = 8
    device: str = "auto"
    meshing: str = "default"
    candidates: str = "3"
    clip_skeleton: bool = True  # clip sampled skeleton points into the dataset frame (the count is reported)

    def __post_init__(self):
        self.validate()

    def validate(self) -> "SampleSettings":
        """UserError for the first bad value (also called by the Python API on a settings it is given)."""
        if self.seeds is None:  # explicit seeds override --num
            _int(self, "num", 1, MAX_NUM)
        _int(self, "seed", 0, MAX_SEED)
        if self.seeds is None and self.seed + self.num - 1 > MAX_SEED:
            raise UserError(f"--seed {self.seed} + --num {self.num} runs past the largest seed 2**63-1")
        if self.seeds is not None:
            object.__setattr__(self, "seeds", _seed_tuple(self.seeds))
        _int(self, "per_skeleton", 1, MAX_PER_SKELETON)
        _int(self, "num_points", 1)
        _int(self, "skeleton_steps", 1)
        _int(self, "latent_steps", 1)
        _int(self, "resolution", *RESOLUTION_RANGE)
        _int(self, "bound_dirs", 1)
        _int(self, "batch_size", 1)
        _choice(self, "meshing", MESHING)
        _candidates(self)
        if not isinstance(self.clip_skeleton, bool):
            raise UserError(f"clip_skeleton must be True or False, got {self.clip_skeleton!r}")
        _device(self)
        return self

    def seed_sequence(self):
        """The skeleton seeds in order: a ``range`` for ``seed``/``num`` (never a list of ``num`` ints)."""
        return self.seeds if self.seeds is not None else range(self.seed, self.seed + self.num)


@dataclass(frozen=True)
class ReconstructSettings:
    """What ``reconstruct`` encodes and meshes. ``split`` None = every split; ``categories`` None = all."""

    split: str | None = "test"
    categories: tuple[str, ...] | None = None
    resolution: int = 128
    num_surface: int = 2048
    num_medial: int | None = None
    bound_dirs: int = 1000
    device: str = "auto"
    limit: int | None = None
    skeleton: str | None = None  # None: "predicted" when a skeleton-predictor run is given, else "stored"
    meshing: str = "default"
    candidates: str = "3"

    def __post_init__(self):
        self.validate()

    def validate(self) -> "ReconstructSettings":
        if self.split is not None and (not isinstance(self.split, str) or not self.split.strip()):
            raise UserError(f"--split must be a split name or 'all', got {self.split!r}")
        cats = self.categories
        if isinstance(cats, str):
            cats = [c.strip() for c in cats.split(",") if c.strip()]
        if cats is not None:
            if not all(isinstance(c, str) and c.strip() for c in cats) or not cats:
                raise UserError(f"--category must list category names, got {self.categories!r}")
            object.__setattr__(self, "categories", tuple(c.strip() for c in cats))
        _int(self, "resolution", *RESOLUTION_RANGE)
        _int(self, "num_surface", 1)
        _int(self, "num_medial", 1, optional=True)
        _int(self, "bound_dirs", 1)
        _int(self, "limit", 1, optional=True)
        if self.skeleton is not None:
            _choice(self, "skeleton", SKELETONS)
        _choice(self, "meshing", MESHING)
        _candidates(self)
        _device(self)
        return self


def resolve(cls, settings, options: dict):
    """``settings`` (or the defaults) with keyword ``options`` applied, validated either way.

    A keyword that is not a field is a TypeError, as for any Python function.
    """
    if settings is not None and not isinstance(settings, cls):
        raise TypeError(f"settings must be a {cls.__name__}, got {type(settings).__name__}")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(options) - names)
    if unknown:
        raise TypeError(f"unexpected keyword argument(s) {unknown}; {cls.__name__} has {sorted(names)}")
    base = settings if settings is not None else cls(**options)
    if settings is not None and options:
        base = dataclasses.replace(settings, **options)  # replace runs __post_init__: validated again
    return base.validate()
