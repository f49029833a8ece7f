"""Licences as data: SPDX-like names from the spellings datasets use, and the ``--licenses`` filter.

``normalize_license`` maps Sketchfab / Objaverse slugs (``by``, ``by-sa``, ``by-nc-nd``, ``cc0``), Sketchfab's
``asset.extras.license`` (``"CC-BY-4.0 (http://creativecommons.org/licenses/by/4.0/)"``), labels such as
``"CC Attribution-ShareAlike"`` or ``"CC-BY 4.0"`` and SPDX ids to one name each: ``CC-BY-4.0``,
``CC-BY-SA-4.0``, ``CC-BY-NC-4.0``, ``CC-BY-NC-SA-4.0``, ``CC-BY-ND-4.0``, ``CC-BY-NC-ND-4.0``, ``CC0-1.0``
(Sketchfab's slugs are its 4.0 licences; a spelling without a version, ``CC-BY``, gets none);
Sketchfab's own licences are ``LicenseRef-Sketchfab-Standard`` / ``LicenseRef-Sketchfab-Editorial``.
A spelling it does not know is kept as written (stripped), so nothing is silently relabelled.

``LicenseFilter`` reads the ``--licenses`` value: a comma list of names or shell patterns to keep, each
optionally prefixed with ``!`` to drop instead (``"!*-NC-*,!*-SA-*"`` keeps what allows commercial use
without share-alike). ``unknown`` matches shapes without a licence.
"""
from __future__ import annotations

import fnmatch
import re
from dataclasses import dataclass

UNKNOWN = "unknown"
_SLUGS = {
    "by": "CC-BY-4.0", "by-sa": "CC-BY-SA-4.0", "by-nd": "CC-BY-ND-4.0", "by-nc": "CC-BY-NC-4.0",
    "by-nc-sa": "CC-BY-NC-SA-4.0", "by-nc-nd": "CC-BY-NC-ND-4.0", "cc0": "CC0-1.0",
    "st": "LicenseRef-Sketchfab-Standard", "ed": "LicenseRef-Sketchfab-Editorial",
    "free-standard": "LicenseRef-Sketchfab-Standard", "standard": "LicenseRef-Sketchfab-Standard",
    "editorial": "LicenseRef-Sketchfab-Editorial",
}
_SPDX_OTHER = {"mit": "MIT", "apache-2.0": "Apache-2.0", "apache 2.0": "Apache-2.0",
               "apache license 2.0": "Apache-2.0", "bsd-3-clause": "BSD-3-Clause", "bsd-2-clause": "BSD-2-Clause",
               "gpl-3.0": "GPL-3.0", "gpl-2.0": "GPL-2.0", "unlicense": "Unlicense", "odc-by-1.0": "ODC-By-1.0",
               "mit license": "MIT", "public domain": "LicenseRef-PublicDomain"}
_WORDS = {"attribution": "by", "sharealike": "sa", "share-alike": "sa", "noncommercial": "nc",
          "non-commercial": "nc", "noderivatives": "nd", "noderivs": "nd", "no-derivatives": "nd"}


def normalize_license(text) -> str | None:
    """A licence as a dataset spells it → an SPDX-like name (None for empty / missing)."""
    if text is None:
        return None
    raw = str(text).strip()
    if not raw:
        return None
    s = re.sub(r"\s*\((?:https?://)?[^)]*\)\s*$", "", raw).strip()  # "CC-BY-4.0 (http://...)"
    low = s.lower()
    if low in _SLUGS:
        return _SLUGS[low]
    if low in _SPDX_OTHER:
        return _SPDX_OTHER[low]
    if re.fullmatch(r"(cc[- ]?0|cc0[- ]1\.0|cc0 public domain|creative commons zero.*)", low):
        return "CC0-1.0"
    m = re.fullmatch(r"(?:cc|creative ?commons|creativecommons)[- _]*(.*?)(?:[- _]*(\d(?:\.\d)?))?", low)
    if m:
        body = m.group(1)
        for w, code in _WORDS.items():
            body = body.replace(w, code)
        parts = [p for p in re.split(r"[- _/]+", body) if p]
        if parts and parts[0] == "by" and set(parts) <= {"by", "sa", "nc", "nd"}:
            order = [p for p in ("nc", "nd", "sa") if p in parts]
            if "nd" in order and "sa" in order:
                return s  # not a real combination: keep it as written
            if order == ["nd", "nc"]:
                order = ["nc", "nd"]
            name = "-".join(["CC-BY"] + [p.upper() for p in order])
            version = m.group(2)
            if version is None:
                return name  # no version given: none is made up
            return f"{name}-{version if '.' in version else version + '.0'}"
    return s


@dataclass(frozen=True)
class LicenseFilter:
    """The ``--licenses`` rule: ``keep`` patterns (empty = all) and ``drop`` patterns (``!``-prefixed)."""

    keep: tuple[str, ...] = ()
    drop: tuple[str, ...] = ()

    @classmethod
    def parse(cls, spec) -> "LicenseFilter | None":
        """``"CC-BY-4.0,CC0-1.0"`` / ``"!*-NC-*"`` / a list of such items → LicenseFilter (None = no filter)."""
        if spec is None:
            return None
        items = spec.split(",") if isinstance(spec, str) else list(spec)
        keep, drop = [], []
        for it in (str(x).strip() for x in items):
            if not it:
                continue
            if it.startswith("!"):
                drop.append(it[1:].strip())
            else:
                keep.append(it)
        if not keep and not drop:
            raise ValueError(f"--licenses names no licence: {spec!r}")
        return cls(tuple(keep), tuple(drop))

    def allows(self, license_: str | None) -> bool:
        name = license_ or UNKNOWN
        match = lambda pats: any(fnmatch.fnmatchcase(name.lower(), p.lower()) for p in pats)  # noqa: E731
        if self.keep and not match(self.keep):
            return False
        return not match(self.drop)


def license_counts(licenses) -> dict[str, int]:
    """Counts per licence name (None → ``unknown``), largest first, then by name."""
    counts: dict[str, int] = {}
    for lic in licenses:
        k = lic if isinstance(lic, str) and lic else UNKNOWN
        counts[k] = counts.get(k, 0) + 1
    return dict(sorted(counts.items(), key=lambda kv: (-kv[1], kv[0])))


def gltf_attribution(path) -> dict:
    """``asset.extras`` of a ``.glb`` / ``.gltf`` (only its JSON is read) → {license, source_title,
    source_author, source_url}, the licence normalised; empty where the file has none or cannot be read
    (the ``load`` stage reports an unreadable file for that shape)."""
    from ..geometry.gltf import GltfError, read_json_chunk

    try:
        doc = read_json_chunk(path)
    except (GltfError, OSError, ValueError):
        return {}
    return attribution_from_extras((doc.get("asset") or {}).get("extras"))


def attribution_from_extras(extras) -> dict:
    """Sketchfab's ``asset.extras`` {license, title, author, source} → the ShapeSource field names."""
    if not isinstance(extras, dict):
        return {}
    out = {"license": normalize_license(extras.get("license")), "source_title": extras.get("title"),
           "source_author": extras.get("author"), "source_url": extras.get("source")}
    return {k: str(v).strip() for k, v in out.items() if isinstance(v, str) and v.strip()}
