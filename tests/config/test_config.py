"""The run configuration: profiles, TOML round trips, flags from the registered configs, provenance,
resume refusals that name the field, reports that never pool two configurations, and which errors
are the user's (exit 2) and which are ours (exit 1)."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest
from fakes import BuggyRanker

from hsgon_local.bench.provenance import digest, first_difference, provenance, split_shared
from hsgon_local.cli import EXIT_BAD_INPUT, EXIT_FAILED, main
from hsgon_local.config.run_config import (
    ConfigError,
    RunConfig,
    field_flags,
    make_run_config,
    perception_presets,
    profile_names,
)
from hsgon_local.config.toml_io import config_to_toml, load_config_file, loads

ROOT = Path(__file__).resolve().parents[2]


def _all_runs() -> list[RunConfig]:
    runs = []
    for backend in profile_names():
        for perception in perception_presets():
            for ranker in ("semantic", "nonhier", "random", "nearest", "llm", "likelihood"):
                try:
                    runs.append(make_run_config(backend, ranker, perception))
                except ConfigError:
                    continue  # likelihood is not served by openai
    return runs


@pytest.mark.parametrize("config", _all_runs(), ids=lambda c: f"{c.backend}-{c.perception}-{c.ranker_choice}")
def test_every_profile_survives_a_toml_round_trip(config: RunConfig, tmp_path: Path) -> None:
    text = config_to_toml(config)
    path = tmp_path / "run.toml"
    path.write_text(text)
    again = load_config_file(path)
    assert again == config
    assert config_to_toml(again) == text


def test_every_flag_has_one_meaning() -> None:
    flags = {spec.flag: spec for spec in field_flags()}
    assert {"--llm-model", "--llm-threads", "--vlm-model", "--mmproj", "--vlm-family", "--lvlm-mode", "--openai-model",
            "--base-url", "--cache-dir", "--scenes", "--width", "--height", "--fov", "--horizon", "--setting",
            "--max-steps"} <= set(flags)
    llamacpp = {"llamacpp-llm", "llamacpp-likelihood", "llamacpp-cooccurrence", "llamacpp-lgx"}
    assert {owner for owner, _ in flags["--llm-model"].targets} == llamacpp
    assert {owner for owner, _ in flags["--base-url"].targets} == {"openai-llm", "openai-lvlm"}


@pytest.mark.parametrize(("toml", "words"), [
    ('backend = "cloud"', "unknown backend 'cloud'"),
    ('[ranker]\ntype = "psychic"', "unknown ranker 'psychic'"),
    ('[ranker]\nmodel = "x"', "must be a table with a 'type'"),
    ('[ranker]\ntype = "semantic"\ntemperature = 2', "semantic has no field 'temperature'"),
    ('[ranker]\ntype = "semantic"\nworkspace_weight = "heavy"', "workspace_weight must be a number"),
    ('[ranker]\ntype = "semantic"\nworkspace_weight = nan', "must be a finite number"),
    ('[environment]\nwidth = 100000', "bad.toml: environment.width must be 16..4096"),
    ('[protocol]\nsetting = "far"', "bad.toml: protocol.setting must be one of"),
    ('[protocol]\nmax_steps = 0', "bad.toml: protocol.max_steps must be 1..100"),
    ('perception = "bogus"', "bad.toml: perception must be one of oracle, oracle-boxes, models, got 'bogus'"),
    ('ranker_choice = "semantic"\n[ranker]\ntype = "random"', "bad.toml: ranker_choice 'semantic' is served by a .* "
     "type is 'random'"),
    ('ranker_choice = "lgx"\nbackend = "openai"', "bad.toml: ranker_choice 'lgx' is not served by the openai backend"),
    ('[ranker]\ntype = "semantic"\nworkspace_weight = -1e300', "bad.toml: ranker.workspace_weight must be in \\[0, "
     "1000\\], got -1e"),
    ('[ranker]\ntype = "nonhier"\nradius = -1', "bad.toml: ranker.radius must be in"),
    ('[environment]\nthor_port = 8200', "bad.toml: environment.thor_port only applies when environment.type is "
     "ai2thor"),
    ('[protocol]\nscan_step_deg = 7.0', "must divide 360"),
    ('[detector]\ntype = "minilm"', "unknown detector 'minilm'"),
    ('colour = "red"', "unknown key"),
    ("this is = = not toml", "not valid TOML"),
])
def test_bad_config_files_name_the_field(toml: str, words: str, tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(toml)
    with pytest.raises(ConfigError, match=words) as info:
        load_config_file(path)
    assert str(path) in str(info.value) and "--" not in str(info.value)  # the file's field, never the flag


def test_a_ranker_choice_or_a_ranker_table_alone_fills_in_the_other(tmp_path: Path) -> None:
    path = tmp_path / "run.toml"
    path.write_text('ranker_choice = "random"\n')
    assert load_config_file(path).ranker.type_name == "random"
    path.write_text('[ranker]\ntype = "nonhier"\nradius = 1.5\n')
    config = load_config_file(path)
    assert config.ranker_choice == "nonhier" and config.ranker.radius == 1.5


def test_a_config_file_and_the_same_flags_give_the_same_bytes(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    flags = ["--ranker", "nonhier", "--setting", "unconstrained", "--seed", "3", "--horizon", "20"]
    assert main(["config", "show", "--toml", *flags]) == 0
    toml = capsys.readouterr().out
    (tmp_path / "run.toml").write_text(toml)
    common = ["episode", "--scene", "DemoKitchen", "--target", "Bread"]
    assert main([*common, *flags, "--out", str(tmp_path / "flags.json")]) == 0
    assert main([*common, "--config", str(tmp_path / "run.toml"), "--out", str(tmp_path / "file.json")]) == 0
    capsys.readouterr()
    assert (tmp_path / "flags.json").read_bytes() == (tmp_path / "file.json").read_bytes()
    record = json.loads((tmp_path / "file.json").read_text())
    assert record["ranker"] == "nonhier" and record["setting"] == "unconstrained"
    assert record["provenance"]["config"]["environment"]["horizon"] == 20.0
    assert record["provenance"]["models"]["text_encoder.model"]["sha256"]


@pytest.mark.parametrize(("argv", "words"), [
    (["--config", "run.toml", "--backend", "openai"], "--config and --backend both given"),
    (["--llm-model", "x.gguf"], "--llm-model is not used by this run's adapters"),
    (["--ranker", "llm", "--llm-model", "/no/such.gguf"], "does not exist"),
    (["--ranker", "likelihood", "--backend", "openai"], "not served by the openai backend"),
    (["--width", "100000", "--height", "100000"], "--width must be 16..4096 pixels"),
    (["--config", "missing.toml"], "can't read"),
])
def test_bad_run_options_exit_2_before_work(argv: list[str], words: str, tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "run.toml").write_text('backend = "local"\n')
    code = main(["episode", "--scene", "DemoKitchen", "--target", "Bread", *argv])
    err = capsys.readouterr().err
    assert code == EXIT_BAD_INPUT and words in err and "Traceback" not in err


def test_provenance_pins_files_and_never_records_credentials() -> None:
    config = make_run_config("openai", "llm", "oracle-boxes", base_url="http://user:secret@127.0.0.1:9/v1")
    record = provenance(config)
    text = json.dumps(record)
    assert "secret" not in text and "user" not in text
    assert record["config"]["ranker"]["base_url"] == "http://127.0.0.1:9/v1"
    assert record["scenes"]["files"][0]["file"] == "ithor_kitchens_bedrooms_v1.json.gz"
    assert digest(record) == digest({**record, "version": "9.9"})  # the version is recorded, not digested
    other = provenance(make_run_config("local", "llm"))
    assert first_difference(record, other)[0] == "config.backend"
    header, own = split_shared([record, other])
    assert "backend" not in header["config"] and own[0]["config"]["backend"] == "openai"


def test_a_bug_in_our_code_exits_1_with_a_traceback_behind_debug(capsys, monkeypatch) -> None:
    import hsgon_local.ranking.config as tables

    monkeypatch.setattr(tables.NearestConfig, "build", lambda self, context: BuggyRanker())
    argv = ["episode", "--scene", "DemoKitchen", "--target", "Bread", "--ranker", "nearest"]
    assert main(argv) == EXIT_FAILED
    err = capsys.readouterr().err
    assert "internal error (KeyError" in err and "--debug" in err and "Traceback" not in err
    assert main(["--debug", *argv]) == EXIT_FAILED
    err = capsys.readouterr().err
    assert "Traceback" in err and "KeyError" in err


# ---------------------------------------------------------------- results that say what produced them


@pytest.fixture(scope="module")
def two_episodes(tmp_path_factory) -> Path:
    content = json.loads((ROOT / "benchmarks" / "episodes_ithor_v1.json").read_text())
    folder = tmp_path_factory.mktemp("eps")
    path = folder / "episodes.json"
    path.write_text(json.dumps({**content, "episodes": content["episodes"][:2]}))
    return path


def _bench(episodes: Path, out: Path, *extra: str) -> list[str]:
    return ["benchmark", "run", "--episodes", str(episodes), "--out", str(out), "--rankers", "semantic",
            "--settings", "constrained", *extra]


def _copy_scenes(tmp_path: Path) -> Path:
    import gzip

    from hsgon_local.world.scenes import builtin_scene_files

    data = json.loads(gzip.open(builtin_scene_files()[0], "rt").read())
    data["description"] = "a copy with another description: same scenes, another file"
    path = tmp_path / "copy.json"
    path.write_text(json.dumps(data))
    return path


def test_resume_with_another_configuration_is_refused_naming_the_field(two_episodes: Path, tmp_path: Path,
                                                                       capsys) -> None:
    out = tmp_path / "r.jsonl"
    assert main(_bench(two_episodes, out, "--limit", "1")) == 0
    before = out.read_bytes()
    changes = [
        (["--backend", "openai"], "config.backend was 'local', this run has 'openai'"),
        (["--perception", "oracle-boxes", "--vlm-model", "/x.gguf", "--mmproj", "/y.gguf"], "does not exist"),
        (["--scenes", str(_copy_scenes(tmp_path))], "config.environment.scenes was '<built-in>'"),
        (["--horizon", "10"], "config.environment.horizon was 30.0, this run has 10.0"),
        (["--max-steps", "3"], "config.protocol.max_steps"),
    ]
    capsys.readouterr()
    for extra, words in changes:
        code = main(_bench(two_episodes, out, "--resume", *extra))
        err = capsys.readouterr().err
        assert code == EXIT_BAD_INPUT, (extra, err)
        assert words in err, (extra, err)
        assert out.read_bytes() == before
    assert main(_bench(two_episodes, out, "--resume")) == 0  # the same options continue it
    assert out.read_bytes().startswith(before) and len(out.read_bytes()) > len(before)


def test_resume_with_another_model_is_refused_naming_the_model_field(two_episodes: Path, tmp_path: Path,
                                                                     capsys) -> None:
    pytest.importorskip("llama_cpp")
    from hsgon_local.bench.benchmark import pending_jobs, plan_jobs
    from hsgon_local.evaluation.episodes import load_episodes

    episodes = load_episodes(two_episodes)[:1]
    smol = plan_jobs(episodes, make_run_config("local", "llm"), ["llm"], ["constrained"])
    gemma_config = make_run_config("local", "llm", llm_model="gemma3-270m-q4_k_m")
    gemma = plan_jobs(episodes, gemma_config, ["llm"], ["constrained"])
    assert smol.jobs[0].key != gemma.jobs[0].key  # the digest keeps them apart even in the key
    from hsgon_local.bench.benchmark import ResultsFileError, header_line

    out = tmp_path / "llm.jsonl"
    out.write_text(header_line(smol))
    with pytest.raises(ResultsFileError, match="config.ranker.model was 'smollm2-135m-instruct-q4_1', this run has "
                                               "'gemma3-270m-q4_k_m'"):
        pending_jobs(gemma, out, resume=True)
    oracle = plan_jobs(episodes, make_run_config("openai"), ["semantic"], ["constrained"])
    boxes = plan_jobs(episodes, make_run_config("openai", perception="oracle-boxes"), ["semantic"], ["constrained"])
    out.write_text(header_line(oracle))
    with pytest.raises(ResultsFileError, match="config.perception was 'oracle', this run has 'oracle-boxes'"):
        pending_jobs(boxes, out, resume=True)


def test_a_report_over_two_configurations_keeps_them_apart(two_episodes: Path, tmp_path: Path, capsys) -> None:
    first, second = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    assert main(_bench(two_episodes, first)) == 0
    assert main(_bench(two_episodes, second, "--horizon", "10")) == 0
    assert main(["benchmark", "report", str(first), str(second), "--out", str(tmp_path / "rep"), "--json"]) == 0
    capsys.readouterr()
    rows = json.loads((tmp_path / "rep" / "report.json").read_text())["rows"]
    assert len(rows) == 2 and all(r["episodes"] == 2 for r in rows)
    assert {r["method"] for r in rows} == {f"HSG-ON-semantic [config {r['config_digest'][:8]}]" for r in rows}
    assert main(["benchmark", "report", str(first), str(first), "--out", str(tmp_path / "rep2")]) == EXIT_BAD_INPUT
    assert "count it twice" in capsys.readouterr().err


def test_labels_name_the_model() -> None:
    assert make_run_config("local", "llm").ranker_label() == "llm (smollm2-135m-instruct-q4_1)"
    assert make_run_config("openai", "llm").ranker_label() == "llm (gpt-4o)"
    assert replace(make_run_config("local"), seed=1).ranker_label() == "semantic"
    assert loads('a = 1\n[b]\nc = "d"\n', "x") == {"a": 1, "b": {"c": "d"}}


def test_perception_noise_is_seeded_per_episode_so_workers_give_the_same_bytes(tmp_path: Path, capsys) -> None:
    content = json.loads((ROOT / "benchmarks" / "episodes_ithor_v1.json").read_text())
    picked = [content["episodes"][0], content["episodes"][3], content["episodes"][6]]  # three scenes
    episodes = tmp_path / "eps.json"
    episodes.write_text(json.dumps({**content, "episodes": picked}))
    noise = ["--perception-noise", "miss=0.3,workspace=0.3,jitter=6"]
    runs = {}
    for name, extra in (("one", ["--workers", "1"]), ("two", ["--workers", "2"]), ("clean", [])):
        out = tmp_path / f"{name}.jsonl"
        argv = ["benchmark", "run", "--episodes", str(episodes), "--out", str(out), "--rankers", "semantic",
                "--settings", "constrained", *extra, *(noise if name != "clean" else [])]
        assert main(argv) == 0
        runs[name] = out.read_bytes()
    capsys.readouterr()
    assert runs["one"] == runs["two"]
    noisy = [json.loads(line) for line in runs["one"].splitlines()[1:]]
    clean = [json.loads(line) for line in runs["clean"].splitlines()[1:]]
    assert [r["queries"]["lvlm_objects"] for r in noisy] != [r["queries"]["lvlm_objects"] for r in clean]
    header = json.loads(runs["one"].splitlines()[0])["header"]["config"]
    assert header["detector"]["miss_rate"] == 0.3 and header["detector"]["jitter"] == 6
    assert header["lvlm"]["wrong_rate"] == 0.3


def test_perception_noise_needs_the_oracle(capsys) -> None:
    assert main(["episode", "--scene", "DemoKitchen", "--target", "Bread", "--backend", "openai", "--perception",
                 "oracle-boxes", "--perception-noise", "workspace=0.2"]) == EXIT_BAD_INPUT
    assert "needs the oracle lvlm (this run's is openai-lvlm)" in capsys.readouterr().err


def test_the_episode_set_fixes_the_movement_budget(tmp_path: Path, capsys) -> None:
    houses = ROOT / "benchmarks" / "episodes_houses_v1.json"
    out = tmp_path / "h.jsonl"
    argv = ["benchmark", "run", "--episodes", str(houses), "--scenes", str(ROOT / "benchmarks" / "houses_v1.json.gz"),
            "--rankers", "random", "--settings", "constrained", "--limit", "1", "--out", str(out)]
    assert main(argv) == 0
    header = json.loads(out.read_text().splitlines()[0])["header"]
    assert header["config"]["protocol"]["max_steps"] == 10  # houses: 10 movements
    assert main([*argv[:-2], "--out", str(tmp_path / "h3.jsonl"), "--max-steps", "3"]) == 0
    capsys.readouterr()
    assert json.loads((tmp_path / "h3.jsonl").read_text().splitlines()[1])["num_steps"] <= 3


def test_provenance_prints_as_toml_and_json_alike(capsys) -> None:
    assert main(["config", "show", "--provenance"]) == 0
    as_json = json.loads(capsys.readouterr().out)
    assert main(["config", "show", "--provenance", "--toml"]) == 0
    as_toml = loads(capsys.readouterr().out, "stdout")
    assert as_toml["scenes"] == as_json["scenes"] and len(as_toml["scenes"]["files"]) == 2
    assert as_toml["digest"] == as_json["digest"]


# ---------------------------------------------------------------- the map mode (issue 21)


def test_the_map_mode_is_recorded_only_when_observed_so_given_digests_stay() -> None:
    given, explicit = make_run_config("local"), make_run_config("local", map="given")
    observed = make_run_config("local", map="observed")
    assert "map" not in given.to_dict()["protocol"] and given.to_dict() == explicit.to_dict()
    assert digest(provenance(given)) == digest(provenance(explicit))
    record = provenance(observed)
    assert record["config"]["protocol"]["map"] == "observed"
    assert digest(record) != digest(provenance(given))
    assert first_difference(provenance(given), record)[0] == "config.protocol.map"
    assert load_config_file_text(config_to_toml(observed)).protocol.map == "observed"


def load_config_file_text(text: str) -> RunConfig:
    return RunConfig.from_dict(loads(text, "test"), "test")


def test_a_bad_map_mode_is_refused_naming_the_field(capsys) -> None:
    with pytest.raises(ConfigError, match="--map"):
        make_run_config("local", map="seen")
    with pytest.raises(ConfigError, match="protocol.map must be one of"):  # a file's field, not the flag (#23)
        load_config_file_text('backend = "local"\n[protocol]\nmap = "partial"\n')
    with pytest.raises(SystemExit) as exit_info:
        main(["episode", "--scene", "FloorPlan1", "--target", "Kettle", "--map", "seen"])
    assert exit_info.value.code == EXIT_BAD_INPUT and "--map" in capsys.readouterr().err


# ---------------------------------------------------------------- the constrained rule (issue 25)


def test_the_constrained_rule_is_recorded_only_when_radius_in_the_constrained_setting() -> None:
    path = make_run_config("local", constrained_rule="path")
    radius, default = make_run_config("local", constrained_rule="radius"), make_run_config("local")
    assert default.protocol.constrained_rule == "radius"  # the paper's wording, the default since issue 25
    assert default.to_dict() == radius.to_dict() and digest(provenance(default)) == digest(provenance(radius))
    assert "constrained_rule" not in path.to_dict()["protocol"]
    # recorded data that names no rule was written under the path rule: it reads back as path, whatever the default
    assert RunConfig.from_dict(path.to_dict(), recorded=True).protocol.constrained_rule == "path"
    assert digest(provenance(RunConfig.from_dict(path.to_dict(), recorded=True))) == digest(provenance(path))
    assert RunConfig.from_dict(radius.to_dict(), recorded=True).protocol.constrained_rule == "radius"
    # a user's configuration file: the file names the rule it was saved with; one that leaves it out gets the default
    assert load_config_file_text(config_to_toml(path)).protocol.constrained_rule == "path"
    assert load_config_file_text('backend = "local"\n').protocol.constrained_rule == "radius"
    constrained_file = 'backend = "local"\n[protocol]\nsetting = "constrained"\n'
    assert load_config_file_text(constrained_file).protocol.constrained_rule == "radius"
    loose_file = config_to_toml(make_run_config("local", setting="unconstrained", constrained_rule="path"))
    assert load_config_file_text(loose_file).protocol.constrained_rule == "path"  # kept, though it acts only constrained
    record = provenance(radius)
    assert record["config"]["protocol"]["constrained_rule"] == "radius"
    assert record["derived"]["setting"]["constrained_rule"] == "radius" and "constrained_rule" not in (
        provenance(path)["derived"]["setting"])
    assert first_difference(provenance(path), record)[0] == "config.protocol.constrained_rule"
    assert load_config_file_text(config_to_toml(radius)).protocol.constrained_rule == "radius"
    # unconstrained, where no movement is cut, either rule is the same measurement: one digest
    loose = [make_run_config("local", setting="unconstrained", constrained_rule=rule) for rule in ("path", "radius")]
    assert digest(provenance(loose[0])) == digest(provenance(loose[1]))


def test_a_bad_constrained_rule_is_refused_naming_the_field(capsys) -> None:
    with pytest.raises(ConfigError, match="--constrained-rule"):
        make_run_config("local", constrained_rule="circle")
    with pytest.raises(ConfigError, match="protocol.constrained_rule must be one of path, radius"):
        load_config_file_text('backend = "local"\n[protocol]\nconstrained_rule = "Radius"\n')
    with pytest.raises(ConfigError, match="protocol.constrained_rule"):
        load_config_file_text('backend = "local"\n[protocol]\nconstrained_rule = 1.2\n')
    for bad in ("circle", ""):
        with pytest.raises(SystemExit) as exit_info:
            main(["episode", "--scene", "FloorPlan1", "--target", "Kettle", "--constrained-rule", bad])
        assert exit_info.value.code == EXIT_BAD_INPUT and "--constrained-rule" in capsys.readouterr().err


def test_house_sets_default_to_the_observed_map_and_resume_across_modes_is_refused(tmp_path: Path, capsys) -> None:
    houses = ROOT / "benchmarks" / "episodes_houses_v1.json"
    out = tmp_path / "h.jsonl"
    argv = ["benchmark", "run", "--episodes", str(houses), "--scenes", str(ROOT / "benchmarks" / "houses_v1.json.gz"),
            "--rankers", "random", "--settings", "constrained", "--limit", "1", "--width", "64", "--height", "64"]
    assert main([*argv, "--out", str(out)]) == 0
    header = json.loads(out.read_text().splitlines()[0])["header"]
    assert header["config"]["protocol"]["map"] == "observed"  # a house's agent knows only what it has seen
    assert "blocked" in json.loads(out.read_text().splitlines()[1])["steps"][0]
    capsys.readouterr()
    assert main([*argv, "--out", str(out), "--resume", "--map", "given"]) == EXIT_BAD_INPUT
    err = capsys.readouterr().err
    assert "protocol.map (--map) was 'observed', this run has 'given'" in err and len(err.splitlines()) == 1
    assert main([*argv, "--out", str(out), "--resume"]) == 0  # the same mode resumes (nothing left to run)
