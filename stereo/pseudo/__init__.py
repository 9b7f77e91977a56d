"""Pseudo-stereo from monocular images: depth → disparity → forward warp → hole filling → `pseudo` layout.

Modules: depth (depth sources), disparity (scale rule, sharpening), warp (z-buffered forward splatting), fill
(hole filling), layout (files on disk, atomic writes), synth (`synthesize`, the whole pipeline over a folder).
`stereo.pseudo.synthesize` is imported on first use, so reading the layout does not compile the warp kernel.
"""
from __future__ import annotations


def __getattr__(name):
    if name == "synthesize":
        from stereo.pseudo.synth import synthesize
        return synthesize
    raise AttributeError(f"module 'stereo.pseudo' has no attribute {name!r}")
