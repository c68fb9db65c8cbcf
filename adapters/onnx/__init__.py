"""Models on onnxruntime (extra ``onnx``): the MiniLM text encoder (``minilm``) and the CenterNet, NanoDet and
YOLO detector exports (``detectors``); their configs in ``config``."""
