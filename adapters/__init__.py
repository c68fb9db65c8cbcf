"""Adapters: one package per model family, each with its config beside its code (``<family>/config.py``).

- ``oracle``: simulator-truth perception (instance masks, parent receptacles), the stand-in for real models;
- ``onnx``: MiniLM text encoder and the CenterNet / NanoDet / YOLO detectors on onnxruntime;
- ``depth``: no model at all: the ``support`` namer (what an object stands on, from depth) and the
  ``depth-plane`` segmenter (a detection box cut to its horizontal plane; fitted surfaces);
- ``llamacpp``: GGUF LLM rankers and VLM workspace naming through llama.cpp;
- ``openai``: rankers and the workspace LVLM on any OpenAI-compatible server;
- ``transformers``: LangSAM (GroundingDINO + SAM/SAM2) and BLIP on torch;
- ``openclip``: OpenCLIP text and image encoders on torch;
- ``ultralytics``: a YOLO ``.pt`` checkpoint the user has, on torch.

A family's config registers itself by name (``hsgon_local.config.adapter_registry``, which lists the module of
each built-in name and imports it on first use); its ``build()`` imports the family's code and heavy packages.

May import: types, graph, ranking (prompts), models (the registry), config (the adapter registry).

Never agent, world, envs, evaluation, robot, bench or cli: an adapter sees a frame, never the simulator's truth
(the oracle family reads the observation's ground-truth channel, the one door the truth has into perception).
"""
