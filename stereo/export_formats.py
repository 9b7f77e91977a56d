"""The export formats and the default export size, apart from the exporter: the command line lists them
without importing torch (`orchestrate models list` with a warm catalog stays torch-free)."""
FORMATS = ("onnx", "torchscript")
SUFFIX = {"onnx": ".onnx", "torchscript": ".pt"}
DEFAULT_SIZE = (256, 512)        # the reference crop (H, W)

# Model and format pairs whose export is known not to reproduce PyTorch, refused before any work: NMRF-SwinT's
# ONNX graph converts with torch 2.13's exporter but onnxruntime's disparity differs from PyTorch's by up to
# 272 px on the reference crop (cause not found; the export's own check would refuse it only after many minutes,
# and `--no-check` would keep a wrong file).
NOT_REPRODUCED = {("nmrf-swint", "onnx"): "onnxruntime's output differs from PyTorch's by up to 272 px on the "
                                          "reference crop (torch 2.13's exporter)"}


def export_refusal(model_name: str, fmt: str) -> str | None:
    """Why `model_name` cannot be exported as `fmt` (a one-line message), or None."""
    reason = NOT_REPRODUCED.get((model_name, fmt))
    return None if reason is None else f"{model_name} cannot be exported as {fmt}: {reason}; nothing was written"
