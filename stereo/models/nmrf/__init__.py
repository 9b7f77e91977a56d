"""NMRF-Stereo re-implemented in our own code, file by file along upstream's module boundaries:
`swin` + `backbone` (Swin-T and the deformable neck), `deform_attn` (multi-scale deformable attention on
grid_sample), `proposal` (DPN), `inference` (neural MRF message passing), `refinement`, `loss`, `downsample`
(super-pixel label modes for the proposal loss), `optim` (upstream's parameter groups), `model` (the network,
registered as `nmrf-swint`)."""
from stereo.models.nmrf.model import NMRF, nmrf_swint  # noqa: F401  (registers the model)
