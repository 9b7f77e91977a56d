"""Evaluation protocols as named data: which pixels count, which metric is the headline, how images are averaged
and how inputs are padded, per benchmark.

Published zero-shot numbers differ between code bases mostly because these rules differ
(`../shared/reference/protocol.md`), so every result names its protocol. `stereo-anything` (the paper) is the
default. The headline metric is always one of `d1 | bad1 | bad2 | bad3`: the ">3 px" KITTI figure of IGEV and
RAFT-Stereo (no 5 % term, which those papers also call D1) is `bad3` here, so it is never mistaken for KITTI D1.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Mapping

from stereo.errors import EvaluationError
from stereo.metrics import AGGREGATIONS, METRICS

BENCHMARKS = ("kitti12", "kitti15", "middlebury", "eth3d")
DEFAULT_PROTOCOL = "stereo-anything"


@dataclass(frozen=True)
class Padding:
    """Pad model inputs to a multiple of `divisor` (and at least `min_size` = (H, W)), replicating edge pixels.

    `placement`: "top-right" puts the extra rows above and the extra columns right of the image (KITTI practice);
    "centre" splits both evenly (RAFT-Stereo's InputPadder). Neither moves the left image relative to the right
    one, so disparities are unchanged; the prediction is cropped back to the original size.
    """

    divisor: int = 32
    min_size: tuple[int, int] | None = None
    placement: str = "top-right"

    def __post_init__(self):
        if self.placement not in ("top-right", "centre"):
            raise ValueError(f"unknown padding placement {self.placement!r}")

    def amounts(self, height: int, width: int) -> tuple[int, int, int, int]:
        """(top, bottom, left, right) pixels to add to an image of height × width."""
        def target(size: int, minimum: int) -> int:
            return max(-(-size // self.divisor) * self.divisor, minimum)
        min_h, min_w = self.min_size or (0, 0)
        dh, dw = target(height, min_h) - height, target(width, min_w) - width
        if self.placement == "top-right":
            return dh, 0, 0, dw
        return dh // 2, dh - dh // 2, dw // 2, dw - dw // 2


@dataclass(frozen=True)
class BenchmarkRule:
    """How one benchmark is scored under one protocol.

    mask: "valid" (every pixel with GT, occluded included) or "nocc" (non-occluded GT only). A pixel is scored
    where the mask holds and min_disp < gt < max_disp (None: no bound). aggregation: "per-image" (percentage per
    image, then the mean) or "pooled" (all pixels of all images together).
    """

    metric: str
    mask: str
    aggregation: str
    padding: Padding
    min_disp: float | None = 0.0
    max_disp: float | None = 192.0
    note: str = ""

    def __post_init__(self):
        if self.metric not in METRICS or self.metric == "epe":
            raise ValueError(f"headline metric must be d1, bad1, bad2 or bad3, got {self.metric!r}")
        if self.mask not in ("valid", "nocc"):
            raise ValueError(f"mask must be 'valid' or 'nocc', got {self.mask!r}")
        if self.aggregation not in AGGREGATIONS:
            raise ValueError(f"aggregation must be one of {AGGREGATIONS}, got {self.aggregation!r}")

    def describe(self) -> str:
        lo = "" if self.min_disp is None else f"{self.min_disp:g} < "
        hi = "" if self.max_disp is None else f" < {self.max_disp:g}"
        return (f"{self.metric} on {self.mask} pixels with {lo}gt{hi}, {self.aggregation}"
                + (f" ({self.note})" if self.note else ""))


@dataclass(frozen=True)
class Protocol:
    """A named set of benchmark rules (one per benchmark id)."""

    name: str
    description: str
    rules: Mapping[str, BenchmarkRule] = field(default_factory=dict)

    def rule(self, benchmark: str) -> BenchmarkRule:
        try:
            return self.rules[benchmark]
        except KeyError:
            raise EvaluationError(f"protocol {self.name!r} has no benchmark {benchmark!r}; "
                                  f"known benchmarks: {', '.join(self.rules)}") from None

    def headline(self, benchmark: str) -> str:
        return self.rule(benchmark).metric


_PROTOCOLS: dict[str, Protocol] = {}


def register_protocol(protocol: Protocol) -> Protocol:
    if protocol.name in _PROTOCOLS:
        raise ValueError(f"protocol {protocol.name!r} registered twice")
    _PROTOCOLS[protocol.name] = protocol
    return protocol


def get_protocol(name: str | Protocol) -> Protocol:
    """The protocol of that name (a Protocol passes through); EvaluationError names the known ones."""
    if isinstance(name, Protocol):
        return name
    try:
        return _PROTOCOLS[name]
    except KeyError:
        raise EvaluationError(f"unknown protocol {name!r}; known protocols: {', '.join(sorted(_PROTOCOLS))}") from None


def list_protocols() -> dict[str, str]:
    """Every protocol name with its one-line description, sorted by name."""
    return {k: _PROTOCOLS[k].description for k in sorted(_PROTOCOLS)}


_KITTI_PAD = Padding(divisor=32, min_size=(384, 1248), placement="top-right")
_PAD32 = Padding(divisor=32, placement="top-right")
_CENTRE32 = Padding(divisor=32, placement="centre")

register_protocol(Protocol(
    "stereo-anything",
    "Stereo Anything (Guo et al.): 0 < gt < 192, KITTI D1 on all GT pixels, Middlebury H Bad 2 and ETH3D Bad 1 on "
    "non-occluded pixels, per-image means; KITTI padded to 384x1248",
    {
        "kitti12": BenchmarkRule("d1", "valid", "per-image", _KITTI_PAD, note="disp_occ"),
        "kitti15": BenchmarkRule("d1", "valid", "per-image", _KITTI_PAD, note="disp_occ_0"),
        "middlebury": BenchmarkRule("bad2", "nocc", "per-image", _PAD32, note="mask0nocc == 255"),
        "eth3d": BenchmarkRule("bad1", "nocc", "per-image", _PAD32, note="mask0nocc == 255"),
    }))

register_protocol(Protocol(
    "igev",
    "IGEV family (IGEV, Selective, MonSter): KITTI >3 px (bad3, no 5% term) pooled over all pixels, 0 < gt < 192; "
    "Middlebury non-occluded gt < 192 Bad 2 and ETH3D non-occluded Bad 1, per image",
    {
        "kitti12": BenchmarkRule("bad3", "valid", "pooled", _CENTRE32, note="'>3px', called D1 in the papers"),
        "kitti15": BenchmarkRule("bad3", "valid", "pooled", _CENTRE32, note="'>3px', called D1 in the papers"),
        "middlebury": BenchmarkRule("bad2", "nocc", "per-image", _CENTRE32),
        "eth3d": BenchmarkRule("bad1", "nocc", "per-image", _CENTRE32, max_disp=None),
    }))

register_protocol(Protocol(
    "raft-stereo",
    "RAFT-Stereo: KITTI gt > 0, >3 px (bad3) pooled; Middlebury Bad 2 and ETH3D Bad 1 on every GT pixel "
    "(occluded included), no 192 cap, per image",
    {
        "kitti12": BenchmarkRule("bad3", "valid", "pooled", _CENTRE32, max_disp=None,
                                 note="'>3px'; RAFT-Stereo itself reports KITTI 2015 only"),
        "kitti15": BenchmarkRule("bad3", "valid", "pooled", _CENTRE32, max_disp=None, note="'>3px'"),
        "middlebury": BenchmarkRule("bad2", "valid", "per-image", _CENTRE32, max_disp=None),
        "eth3d": BenchmarkRule("bad1", "valid", "per-image", _CENTRE32, max_disp=None),
    }))

assert all(set(p.rules) == set(BENCHMARKS) for p in _PROTOCOLS.values())
