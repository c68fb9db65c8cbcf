"""Models on onnxruntime (extra ``onnx``): the MiniLM text encoder (``minilm``) and the CenterNet, NanoDet and
YOLO detector exports (``detectors``); their configs in ``config``."""

# How the worker threads of a multi-threaded session wait for work: "off" sleeps at once, "run" spins while a run
# lasts and sleeps when it ends. Here, where both the configs and the sessions read it, so that loading a config
# loads no session code.
SPIN_CHOICES = ("off", "run")
