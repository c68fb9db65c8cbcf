"""OpenCLIP text and image encoders on torch (extra ``openclip``: ``encoders``); their configs in ``config``."""
