"""Model registry (timm-like): `register_model`, `create_model(name, **args)`, `list_models()`.

Built-in models register themselves in the modules of this package (imported on first use). A user's own model
needs no registration: name it by import path, `create_model("my_pkg.my_module:MyNet", **args)` (the callable
is called with the args and must return an `nn.Module` honouring the contract below). The config spelling
`create_model("target", target="my_pkg.my_module:MyNet", **args)` is accepted as the same thing; either way the
model's canonical name (stored in checkpoints) is the import path.

Contract: `forward(left, right)` on ImageNet-normalised B×3×H×W tensors. In `eval()` it returns B×1×H×W disparity
(px, left view) at input resolution; in `train()` it returns what the loss needs: `model.loss(output, disp, valid)`
when the model defines it, otherwise `stereo.models.loss.sequence_loss` (a tensor, or a list of intermediate
full-resolution predictions, coarse to fine, weighted by `model.loss_weights` when set). `model.max_disp`
(default 192) bounds supervision. A model with `trainable = False` (e.g. `sgbm`) is refused by the trainer.
"""
from stereo.models.registry import (DEFAULT_MAX_DISP, ModelEntry, canonical_name, create_model,  # noqa: F401
                                    is_import_path, list_models, register_model)
from stereo.models.checkpoint import (load_checkpoint, load_into, load_model, load_weights,  # noqa: F401
                                      save_checkpoint)
