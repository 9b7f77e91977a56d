"""Stereo library: formats, datasets, transforms, models, training, evaluation, pseudo-stereo.

Usable on its own (`from stereo import datasets, models, train, evaluate`); it never imports `orchestrator`.
"""
__version__ = "0.1.0"
