"""LightStereo S/M/L/LX re-implemented with OpenStereo's state-dict names (backbone, aggregation, model, loss)."""
from stereo.models.lightstereo.model import LightStereo, VARIANTS  # noqa: F401  (registers the four models)
