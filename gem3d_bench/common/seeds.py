"""Per-item seeds: a shape's (or a step's) randomness depends on its id, never on order or worker count."""
from __future__ import annotations

import hashlib


def derive_seed(seed: int, item_id: str, salt: str = "") -> int:
    """A non-negative int63 from ``(seed, item_id, salt)`` (BLAKE2b; stable across processes and versions)."""
    h = hashlib.blake2b(f"{seed}\x00{item_id}\x00{salt}".encode(), digest_size=8).digest()
    return int.from_bytes(h, "little") >> 1
