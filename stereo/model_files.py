"""Model arguments that name files, apart from the models: the planner keys them by content without importing
torch."""
# model arguments that only choose initial weights (e.g. a local ImageNet backbone file): a model rebuilt to
# receive a checkpoint's weights is built without them, so the file need not exist where the checkpoint is used
# (`pretrained_backbone`: LightStereo's old name for `backbone_weights`)
INIT_ONLY_ARGS = ("backbone_weights", "pretrained_backbone")
