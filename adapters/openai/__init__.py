"""Any OpenAI-compatible server (extra ``openai``): the HSG-ON-LLM ranker and the workspace LVLM with an on-disk
response cache (``client``); their configs in ``config``."""
