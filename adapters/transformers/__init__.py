"""Models on transformers and torch (extra ``transformers``): LangSAM (GroundingDINO + SAM/SAM2) and BLIP
(``models``); their configs in ``config``."""
