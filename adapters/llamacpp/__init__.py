"""The local backend: GGUF models through llama.cpp (llama-cpp-python) as rankers and workspace LVLM.

- ``runtime``: one model per adapter instance (its own context and KV cache), prompt rendering,
  the prefix-cache policy, the config (``LlamaCppConfig``);
- ``ranker``: ``LlamaCppRanker`` (``name = "llm"``), HSG-ON-LLM under a JSON grammar;
- ``likelihood``: ``LlamaCppLikelihoodRanker`` (``name = "likelihood"``), log-probability scoring
  (optionally calibrated, PMI), and ``LlamaCppCooccurrenceRanker`` (``name = "cooccurrence"``);
- ``lgx``: ``LlamaCppObjectRanker`` (``name = "lgx"``), the LGX-style baseline choosing an object;
- ``vlm``: ``LlamaCppWorkspaceLVLM`` (``name = "llamacpp-vlm"``), LLaVA / Qwen-VL workspace naming.

Model files are paths here; names resolve through ``hsgon_local.models.registry`` (the run configuration
does that). ``llama_cpp`` is imported lazily, never by importing this package.
"""

from hsgon_local.adapters.llamacpp.lgx import LlamaCppObjectRanker
from hsgon_local.adapters.llamacpp.likelihood import LlamaCppCooccurrenceRanker, LlamaCppLikelihoodRanker
from hsgon_local.adapters.llamacpp.ranker import LlamaCppRanker
from hsgon_local.adapters.llamacpp.runtime import LlamaCppConfig
from hsgon_local.adapters.llamacpp.vlm import LlamaCppWorkspaceLVLM

__all__ = [
    "LlamaCppConfig",
    "LlamaCppCooccurrenceRanker",
    "LlamaCppLikelihoodRanker",
    "LlamaCppObjectRanker",
    "LlamaCppRanker",
    "LlamaCppWorkspaceLVLM",
]
