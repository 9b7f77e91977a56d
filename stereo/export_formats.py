"""The export formats and the default export size, apart from the exporter: the command line lists them
without importing torch (`orchestrate models list` with a warm catalog stays torch-free)."""
FORMATS = ("onnx", "torchscript")
SUFFIX = {"onnx": ".onnx", "torchscript": ".pt"}
DEFAULT_SIZE = (256, 512)        # the reference crop (H, W)
