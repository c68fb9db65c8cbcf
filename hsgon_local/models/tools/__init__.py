"""Developer tools for model files: requantising, CPU features for the llama.cpp build, random-weight VLMs.

May import: types, models, ranking, adapters (the llama.cpp runtime, the prompts a VLM is built for).
"""
