"""Build-flag detection on fake /proc/cpuinfo texts (and the record install.sh writes)."""

from __future__ import annotations

import json

import pytest

from hsgon_local.models.tools import cpu_features
from hsgon_local.models.tools.cpu_features import RECORD_FILE, choose_build, detect, main, parse_flags, read_record, record

HASWELL = "fpu vme sse sse2 ssse3 sse4_1 sse4_2 avx avx2 fma f16c bmi1 bmi2 popcnt"
SAPPHIRE = (HASWELL + " avx512f avx512dq avx512ifma avx512cd avx512bw avx512vl avx_vnni avx512_bf16 avx512vbmi "
            "avx512_vbmi2 avx512_vnni avx512_bitalg avx512_vpopcntdq amx_bf16 avx512_fp16 amx_tile amx_int8")
SKYLAKE_X = HASWELL + " avx512f avx512dq avx512cd avx512bw avx512vl"
KNIGHTS_LANDING = HASWELL + " avx512f avx512cd avx512er avx512pf"  # AVX-512F without BW/VL
SANDY_BRIDGE = "fpu sse sse2 ssse3 sse4_1 sse4_2 avx popcnt"


def cpuinfo(flags: str, processors: int = 2) -> str:
    block = ("processor\t: {n}\nvendor_id\t: GenuineIntel\nmodel name\t: Test CPU\nflags\t\t: {flags}\n"
             "bugs\t\t: spectre_v1\n\n")
    return "".join(block.format(n=n, flags=flags) for n in range(processors))


def options_of(flags: str) -> dict[str, bool]:
    return choose_build(parse_flags(cpuinfo(flags))).options


def test_sapphire_rapids_gets_avx512_with_vnni_bf16_and_never_amx():
    choice = choose_build(parse_flags(cpuinfo(SAPPHIRE)))
    assert choice.build == "avx512"
    on = {k for k, v in choice.options.items() if v}
    assert {"GGML_AVX512", "GGML_AVX512_VNNI", "GGML_AVX512_BF16", "GGML_AVX512_VBMI", "GGML_AVX2"} <= on
    assert not any(v for k, v in choice.options.items() if "AMX" in k) and choice.options["GGML_NATIVE"] is False
    assert "-DGGML_AMX_INT8=OFF" in choice.cmake_args and "-DGGML_AVX512=ON" in choice.cmake_args
    assert "AMX present, kept off" in choice.reason


def test_plain_avx512_without_vnni_or_bf16():
    options = options_of(SKYLAKE_X)
    assert options["GGML_AVX512"] and not options["GGML_AVX512_VNNI"] and not options["GGML_AVX512_BF16"]


@pytest.mark.parametrize("flags", [HASWELL, KNIGHTS_LANDING])
def test_no_usable_avx512_falls_back_to_the_portable_flags(flags):
    choice = choose_build(parse_flags(cpuinfo(flags)))
    assert choice.build == "avx2"
    assert choice.cmake_args == (
        "-DGGML_NATIVE=OFF -DGGML_AMX_TILE=OFF -DGGML_AMX_INT8=OFF -DGGML_AMX_BF16=OFF -DGGML_AVX=ON -DGGML_AVX2=ON "
        "-DGGML_FMA=ON -DGGML_F16C=ON -DGGML_BMI2=ON -DGGML_AVX512=OFF -DGGML_AVX512_VNNI=OFF -DGGML_AVX512_VBMI=OFF "
        "-DGGML_AVX512_BF16=OFF"
    )  # exactly the portable line docs/ENVIRONMENT documents, plus the explicit AVX-512 extras off


def test_no_avx2_gets_the_baseline_and_says_what_is_missing():
    choice = choose_build(parse_flags(cpuinfo(SANDY_BRIDGE)))
    assert choice.build == "generic" and not choice.options["GGML_AVX2"] and not choice.options["GGML_AVX"]
    assert "avx2" in choice.reason and "fma" in choice.reason


@pytest.mark.parametrize("text", ["", "processor : 0\nFeatures : fp asimd evtstrm aes\n", "garbage\x00\xff", "flags:\n"])
def test_texts_without_x86_flags_give_no_flags(text):
    assert parse_flags(text) == frozenset()
    assert choose_build(parse_flags(text)).build == "generic"


def test_detect_reads_a_file_and_records_the_choice(tmp_path, monkeypatch):
    monkeypatch.setattr(cpu_features.platform, "machine", lambda: "x86_64")
    info = tmp_path / "cpuinfo"
    info.write_text(cpuinfo(SAPPHIRE))
    choice = detect(info)
    assert choice.build == "avx512"
    path = record(tmp_path, choice)
    assert path.name == RECORD_FILE
    data = read_record(tmp_path)
    assert data["build"] == "avx512" and data["cmake_args"] == choice.cmake_args
    assert detect(tmp_path / "missing").build == "avx2"  # unreadable: the portable build, never native
    monkeypatch.setattr(cpu_features.platform, "machine", lambda: "aarch64")
    assert detect(info).cmake_args == ""


def test_read_record_refuses_foreign_or_broken_files(tmp_path):
    assert read_record(tmp_path) is None
    (tmp_path / RECORD_FILE).write_text("{not json")
    assert read_record(tmp_path) is None
    (tmp_path / RECORD_FILE).write_text(json.dumps({"schema": "other"}))
    assert read_record(tmp_path) is None


def test_cli_prints_the_cmake_args_and_records(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(cpu_features.platform, "machine", lambda: "x86_64")
    info = tmp_path / "cpuinfo"
    info.write_text(cpuinfo(SAPPHIRE))
    assert main(["--cmake-args", "--cpuinfo", str(info), "--record", str(tmp_path)]) == 0
    assert capsys.readouterr().out.strip() == detect(info).cmake_args
    assert read_record(tmp_path)["build"] == "avx512"
    assert main(["--cmake-args", "--cpuinfo", str(info), "--portable"]) == 0
    assert "-DGGML_AVX512=OFF" in capsys.readouterr().out
    assert main(["--record", str(tmp_path / "nope")]) == 2
    assert "not a folder" in capsys.readouterr().err


def test_models_doctor_prints_the_recorded_build(tmp_path, capsys, monkeypatch):
    from hsgon_local.cli import main

    monkeypatch.setattr(cpu_features.sys, "prefix", str(tmp_path))
    assert main(["models", "doctor"]) == 0
    assert "not recorded" in capsys.readouterr().out
    record(tmp_path, choose_build(parse_flags(cpuinfo(SAPPHIRE))))
    assert main(["models", "doctor", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["llama_build"]["build"] == "avx512" and "-DGGML_AMX_INT8=OFF" in data["recommended"]


def test_smoke_test_fails_on_a_bad_model_and_passes_on_the_real_one(tmp_path):
    from hsgon_local.models.tools.cpu_features import smoke_test

    pytest.importorskip("llama_cpp")
    bad = tmp_path / "broken.gguf"
    bad.write_bytes(b"GGUF but not really")
    ok, detail = smoke_test(bad)
    assert ok is False and "decode failed" in detail
    ok, detail = smoke_test()  # the registry's SmolLM2 when installed
    assert ok in (True, None) and ("decoded" in detail if ok else "no model" in detail)
