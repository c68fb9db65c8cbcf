"""An Ultralytics YOLO ``.pt`` checkpoint on PyTorch (extra ``torch``: ``detector``); its config in ``config``."""
