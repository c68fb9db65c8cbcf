"""MiniLM's tokenizer settings under both ``tokenizers`` APIs: < 1.0 (enable_padding / enable_truncation) and
>= 1.0 (padding / truncation properties, compile()). The installed version runs for real on a tokenizer built
here; the other API through a stand-in that records what it is given. That the real MiniLM embeddings are the
same under 0.2x and 1.x is checked by .ci/run (tools/minilm_embeddings.py, the demo venv against the test venv).
"""

from __future__ import annotations

import types

import pytest

tokenizers = pytest.importorskip("tokenizers", reason="needs the onnx extra: pip install 'hsgon-local[onnx]'")

from hsgon_local.adapters.onnx.minilm import MAX_TOKENS, configure_tokenizer  # noqa: E402

VOCAB = {"[PAD]": 0, "[UNK]": 1, "kettle": 2, "on": 3, "the": 4, "countertop": 5}


def built_tokenizer():
    tokenizer = tokenizers.Tokenizer(tokenizers.models.WordLevel(VOCAB, unk_token="[UNK]"))
    tokenizer.pre_tokenizer = tokenizers.pre_tokenizers.Whitespace()
    return tokenizer


def test_the_installed_api_pads_to_the_longest_and_truncates():
    encoder = configure_tokenizer(tokenizers, built_tokenizer(), max_length=3)
    long, short = encoder.encode_batch(["kettle on the countertop", "kettle"])
    assert long.ids == [2, 3, 4]  # truncated at 3, from the right
    assert long.attention_mask == [1, 1, 1]
    assert short.ids == [2, 0, 0] and short.attention_mask == [1, 0, 0] and short.type_ids == [0, 0, 0]
    (alone,) = encoder.encode_batch(["the kettle"])
    assert alone.ids == [4, 2]  # padded to the batch's longest, not to a fixed length


class OldTokenizer:
    """The tokenizers < 1.0 API: settings through methods, the tokenizer itself encodes."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, dict]] = []

    def no_padding(self) -> None:
        self.calls.append(("no_padding", {}))

    def enable_truncation(self, **kwargs) -> None:
        self.calls.append(("enable_truncation", kwargs))

    def enable_padding(self, **kwargs) -> None:
        self.calls.append(("enable_padding", kwargs))


def test_the_pre_1_0_api():
    tokenizer = OldTokenizer()
    assert configure_tokenizer(types.SimpleNamespace(), tokenizer) is tokenizer
    assert tokenizer.calls == [
        ("no_padding", {}),  # tokenizer.json's fixed length of 128 goes first
        ("enable_truncation", {"max_length": MAX_TOKENS}),
        ("enable_padding", {"pad_id": 0, "pad_type_id": 0, "pad_token": "[PAD]"}),  # no length: the longest
    ]


class Options(dict):
    def __init__(self, *args, **kwargs) -> None:
        assert not args
        super().__init__(kwargs)


class NewTokenizer:
    """The tokenizers >= 1.0 API: settings are properties, compile() gives the encoder; no enable_* methods."""

    padding = truncation = None

    def compile(self):
        return ("compiled", self.padding, self.truncation)


def test_the_1_x_api():
    module = types.SimpleNamespace(Padding=Options, Truncation=Options)
    compiled, padding, truncation = configure_tokenizer(module, NewTokenizer())
    assert compiled == "compiled"
    assert truncation == {"max_length": MAX_TOKENS}
    assert padding == {"pad_id": 0, "pad_type_id": 0, "pad_token": "[PAD]"}  # no length: the batch's longest
