"""MiniLM embeddings across tokenizers APIs: one venv writes them, another compares (.ci/run: the demo venv has
tokenizers 1.x, the test venv 0.2x; adapters/onnx/minilm.py sets padding and truncation through either API).

    python tools/minilm_embeddings.py write FILE       embeddings of fixed texts, with the tokenizers version
    python tools/minilm_embeddings.py compare FILE     the same texts here; exit 1 if any vector differs

The texts include a batch of unequal lengths (padding is masked out, so a text's vector must not depend on its
batch) and one longer than the 256-token truncation.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

TEXTS = [
    "kettle",
    "a kettle on the countertop beside the stove",
    "countertop",
    "the bedroom desk with a laptop, a pen and a book",
    " ".join(["sink"] * 400),  # truncated at 256 tokens
]
TOLERANCE = 1e-5  # max abs difference per component (the vectors are L2-normalised)


def embeddings() -> tuple[str, np.ndarray]:
    import tokenizers
    from hsgon_local.adapters.onnx.minilm import MiniLMTextEncoder

    encoder = MiniLMTextEncoder(cache_size=0)
    batch = encoder.encode(TEXTS)
    one_by_one = np.stack([encoder.encode([t])[0] for t in TEXTS])
    if not np.allclose(batch, one_by_one, atol=TOLERANCE, rtol=0):
        raise SystemExit("MiniLM: a text's vector depends on its batch (padding not masked?)")
    return tokenizers.__version__, batch


def main(argv: list[str]) -> int:
    if len(argv) != 2 or argv[0] not in ("write", "compare"):
        print(__doc__, file=sys.stderr)
        return 2
    command, path = argv[0], Path(argv[1])
    version, vectors = embeddings()
    if command == "write":
        path.write_text(json.dumps({"tokenizers": version, "texts": TEXTS, "vectors": vectors.tolist()}))
        print(f"MiniLM: {len(TEXTS)} embeddings under tokenizers {version} written to {path}")
        return 0
    ref = json.loads(path.read_text())
    if ref["texts"] != TEXTS:
        print(f"MiniLM: {path} holds other texts", file=sys.stderr)
        return 1
    diff = float(np.abs(np.asarray(ref["vectors"], dtype=np.float32) - vectors).max())
    verdict = "equal" if diff <= TOLERANCE else "DIFFERENT"
    print(f"MiniLM embeddings under tokenizers {version} vs {ref['tokenizers']}: {verdict} (max |diff| {diff:.2e})")
    return 0 if diff <= TOLERANCE else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
