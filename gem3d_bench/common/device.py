"""The device vocabulary of every ``--device``: ``auto | cpu | cuda | cuda:I``."""
from __future__ import annotations

import re

from .errors import UserError

DEVICE_HELP = "auto | cpu | cuda | cuda:I (auto: cuda where available, else cpu)"
_PATTERN = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


def check_device(text: str, what: str = "--device") -> str:
    """``text`` if it is in the vocabulary (no torch import), else a UserError."""
    if not isinstance(text, str) or not _PATTERN.match(text.strip()):
        raise UserError(f"{what} must be {DEVICE_HELP}, got {text!r}")
    return text.strip()


def pick_device(text: str = "auto", *, local_rank: int | None = None, what: str = "--device"):
    """The ``torch.device`` for ``text``; ``cuda`` under torchrun means ``cuda:LOCAL_RANK``.

    A CUDA request without a CUDA device (or with an index past the last one) is a UserError.
    """
    import torch

    text = check_device(text, what)
    if text == "auto":
        text = "cuda" if torch.cuda.is_available() else "cpu"
    if text.startswith("cuda"):
        if not torch.cuda.is_available():
            raise UserError(f"{what} {text}: no CUDA device is available (this torch build: {torch.__version__})")
        if text == "cuda" and local_rank is not None:
            text = f"cuda:{local_rank}"
        if ":" in text and int(text.split(":")[1]) >= torch.cuda.device_count():
            raise UserError(f"{what} {text}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    return torch.device(text)
