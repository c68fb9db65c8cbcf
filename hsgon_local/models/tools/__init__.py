"""Developer tools for model files: requantising, CPU features for the llama.cpp build, random-weight VLMs."""
