"""The local backend: GGUF models through llama.cpp (llama-cpp-python) as rankers and workspace LVLM.

- ``runtime``: one model per adapter instance (its own context and KV cache), prompt rendering,
  the prefix-cache policy, the config (``LlamaCppConfig``);
- ``ranker``: ``LlamaCppRanker`` (``name = "llm"``), HSG-ON-LLM under a JSON grammar;
- ``likelihood``: ``LlamaCppLikelihoodRanker`` (``name = "likelihood"``), log-probability scoring
  (optionally calibrated, PMI), and ``LlamaCppCooccurrenceRanker`` (``name = "cooccurrence"``);
- ``lgx``: ``LlamaCppObjectRanker`` (``name = "lgx"``), the LGX-style baseline choosing an object;
- ``vlm``: ``LlamaCppWorkspaceLVLM`` (``name = "llamacpp-vlm"``), LLaVA / Qwen-VL workspace naming;
- ``config``: the adapters' registered configs (names resolve through ``hsgon_local.models.registry``).

Model files are paths in the adapters; the configs resolve names. ``llama_cpp`` is imported lazily, never by
importing this package; importing it or its ``config`` loads no adapter code.
"""
