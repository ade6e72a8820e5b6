"""loopgap.toml parsing: defaults are the study's, and every bad key or value names itself."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner

from loopgap.cli import cli
from loopgap.config import AppConfig, ConfigFileError, config_from_dict, load_config
from loopgap.errors import ConfigError


def test_defaults_are_the_studys() -> None:
    cfg = AppConfig()
    assert cfg.agent.score_threshold == 0.3 and cfg.agent.nms_iou == 0.2 and cfg.agent.min_track_hits == 4
    assert cfg.agent.planner_classes == ("car",)
    assert cfg.sim.models == 16 and cfg.sim.routes == 36
    assert cfg.metrics.max_range_m == 50.0


def test_file_overrides_and_sources(tmp_path: Path) -> None:
    path = tmp_path / "loopgap.toml"
    path.write_text("[sim]\nroutes = 12\nhz = 20\n[agent]\nplanner_classes = ['car', 'pedestrian']\n")
    loaded = load_config(path)
    assert loaded.config.sim.routes == 12 and loaded.config.sim.hz == 20.0
    assert isinstance(loaded.config.sim.hz, float)
    assert loaded.config.agent.planner_classes == ("car", "pedestrian")
    assert loaded.sources["sim.routes"] == str(path) and loaded.sources["sim.seed"] == "default"


@pytest.mark.parametrize(
    ("doc", "message"),
    [
        ({"simm": {}}, "config key 'simm': unknown section"),
        ({"sim": {"routs": 3}}, "config key 'sim.routs': unknown key"),
        ({"sim": {"routes": "many"}}, "config key 'sim.routes': expected an integer, got str 'many'"),
        ({"sim": {"routes": 1.5}}, "config key 'sim.routes': expected an integer"),
        ({"sim": {"hz": True}}, "config key 'sim.hz': expected a number, got bool"),
        ({"agent": {"planner_classes": "car"}}, "config key 'agent.planner_classes': expected a list"),
        ({"agent": {"planner_classes": [1]}}, "config key 'agent.planner_classes[0]': expected str"),
        ({"sim": 3}, "config key 'sim': expected a table [sim]"),
        ({"ingest": {"adapter_topics": {"detections": 5}}}, "config key 'ingest.adapter_topics.detections'"),
    ],
)
def test_errors_name_the_key(doc: dict, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        config_from_dict(doc, "x.toml")
    assert message in str(info.value)
    assert str(info.value).startswith("x.toml: ")


@pytest.mark.parametrize(
    ("query", "message"),
    [
        ({"timeout_s": 0}, "timeout_s must be a positive number of seconds"),
        ({"timeout_s": -1}, "timeout_s must be a positive number of seconds"),
        ({"timeout_s": float("nan")}, "query.timeout_s"),
        ({"timeout_s": float("inf")}, "timeout_s must be a positive number of seconds"),
        ({"threads": -1}, "threads must be >= 0"),
        ({"memory_limit": "lots"}, "memory_limit must be a size such as '4GiB'"),
        ({"memory_limit": "4XB"}, "memory_limit must be a size"),
        ({"memory_limit": "-1GB"}, "memory_limit must be a size"),
        ({"memory_limit": 4}, "config key 'query.memory_limit': expected str"),
    ],
)
def test_query_limits_are_checked_issue11(query: dict, message: str) -> None:
    with pytest.raises(ConfigError) as info:
        config_from_dict({"query": query}, "x.toml")
    assert message in str(info.value) and "\n" not in str(info.value)


def test_query_defaults() -> None:
    cfg = AppConfig().query
    assert (cfg.timeout_s, cfg.memory_limit, cfg.threads) == (60.0, "", 0)


def test_bad_toml_and_missing_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[sim\nroutes = 3\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(bad)
    with pytest.raises(ConfigError, match="file not found"):
        load_config(tmp_path / "missing.toml")


def test_env_overrides_store_root(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("LOOPGAP_STORE", "/data/store")
    loaded = config_from_dict({})
    assert loaded.config.store.root == "/data/store" and loaded.sources["store.root"] == "$LOOPGAP_STORE"


def test_config_show(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("[sim]\nroutes = 7\n")
    runner = CliRunner()
    res = runner.invoke(cli, ["--config", str(path), "config", "show", "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.output)
    assert doc["sim.routes"] == {"value": 7, "source": str(path)}
    assert doc["sim.models"]["source"] == "default"
    table = runner.invoke(cli, ["--config", str(path), "config", "show"])
    assert table.exit_code == 0 and "sim.routes" in table.output


def test_config_error_is_one_line_exit_1(tmp_path: Path) -> None:
    path = tmp_path / "c.toml"
    path.write_text("[sim]\nroutes = 'x'\n")
    res = CliRunner().invoke(cli, ["--config", str(path), "config", "show"])
    assert res.exit_code == 1
    assert res.output.strip() == f"loopgap: error: {path}: config key 'sim.routes': expected an integer, got str 'x'"


# --- issue 11, defect 10 --------------------------------------------------------------------------------------


@pytest.mark.parametrize(("text", "message"), [
    ("[metrics]\nmax_range_m = -1.0\n", "config key 'metrics': max_range_m must be > 0 (inf for no limit), got -1.0"),
    ("[metrics]\nmax_range_m = 0\n", "config key 'metrics': max_range_m must be > 0 (inf for no limit), got 0.0"),
    ("[metrics]\nmax_range_m = nan\n", "config key 'metrics.max_range_m': expected a number, got nan"),
    ("[sim]\nhz = nan\n", "config key 'sim.hz': expected a number, got nan"),
    ("[ingest]\nmax_chunk_ratio = 0\n", "config key 'ingest': max_chunk_ratio must be an integer >= 1, got 0"),
    ("[ingest]\nmax_chunk_uncompressed_mb = -5\n",
     "config key 'ingest': max_chunk_uncompressed_mb must be an integer >= 1, got -5"),
    ("[ingest]\njobs = -1\n", "config key 'ingest': jobs must be >= 0 (0: one per core), got -1"),
    ("[sim]\nstop_sign_penalty = 1.5\n", "config key 'sim': stop_sign_penalty must be in [0, 1], got 1.5"),
])
def test_impossible_numbers_are_refused_11(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "loopgap.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value) == f"{path}: {message}"
    assert load_config(_written(tmp_path, "[metrics]\nmax_range_m = inf\n")).config.metrics.max_range_m == float("inf")


def _written(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "other.toml"
    path.write_text(text)
    return path


def test_binary_config_file_is_one_line_11(tmp_path: Path) -> None:
    path = tmp_path / "loopgap.toml"
    path.write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00\x00\rIHDR\xff\xfe")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    assert str(info.value) == f"{path}: not valid TOML: not UTF-8 text (byte 0x89 at offset 0)"
    res = CliRunner().invoke(cli, ["--config", str(path), "config", "show"])
    assert res.exit_code == 1
    assert res.output == f"loopgap: error: {info.value}\n"


# --- issue 13: file-level errors name the file, not a key ----------------------------------------------------


def test_file_errors_name_the_file_not_a_key_13(tmp_path: Path) -> None:
    # Regression: a missing or unparsable file read "<file>: config key '-': ...", blaming a key named "-".
    bad = tmp_path / "bad.toml"
    bad.write_text("a = [\n")
    for path, problem in ((tmp_path / "missing.toml", "file not found"), (tmp_path, "is a directory, not a file"),
                          (bad, "not valid TOML: ")):
        with pytest.raises(ConfigFileError) as info:
            load_config(path)
        assert str(info.value).startswith(f"{path}: {problem}") and "config key" not in str(info.value)
        assert isinstance(info.value, ConfigError), "callers catching ConfigError still catch it"


def test_missing_config_option_is_a_usage_error_13(tmp_path: Path) -> None:
    # Regression: `--config missing.toml` exited 1 with "missing.toml: config key '-': file not found".
    res = CliRunner().invoke(cli, ["--config", str(tmp_path / "missing.toml"), "status"])
    assert res.exit_code == 2
    assert res.output.splitlines() == [
        f"loopgap: error: Invalid value for '--config': File '{tmp_path / 'missing.toml'}' does not exist "
        "(see 'loopgap -h')"]


def test_unparsable_config_is_one_line_exit_1_13(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("a = [\n")
    res = CliRunner().invoke(cli, ["--config", str(bad), "config", "show"])
    assert res.exit_code == 1
    assert res.output == f"loopgap: error: {bad}: not valid TOML: Invalid value (at end of document)\n"
