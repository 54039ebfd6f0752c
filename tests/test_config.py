import pytest

from cds_service.config import Config, defaults_toml, load_config
from cds_service.errors import ConfigError


def test_defaults_are_the_embedded_loopback_peer():
    c = load_config(environ={})
    assert c.zenoh.mode == "peer" and c.zenoh.listen == ["tcp/127.0.0.1:7447"]
    assert c.zenoh.multicast_scouting is False and c.zenoh.gossip_scouting is False
    assert c.service.rate_hz == 200.0 and c.service.watchdog_timeout_s == 0.1


def test_file_then_environment_then_flags(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[service]\nrate_hz = 500\nrobot_id = "r1"\n[sim]\ngui = true\n')
    c = load_config(path, environ={})
    assert c.service.rate_hz == 500.0 and c.service.robot_id == "r1" and c.sim.gui is True
    c = load_config(path, environ={"CDS_SERVICE_RATE_HZ": "1000", "CDS_ZENOH_CONNECT": '["tcp/10.0.0.1:7447"]'})
    assert c.service.rate_hz == 1000.0 and c.zenoh.connect == ["tcp/10.0.0.1:7447"]
    c = load_config(path, {"service.rate_hz": 100.0}, environ={"CDS_SERVICE_RATE_HZ": "1000"})
    assert c.service.rate_hz == 100.0


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[service]\nrate_hz = 0\n", r"\[service\] rate_hz = 0.0: must be in \[1, 2000\]"),
        ("[service]\nclock = 'fast'\n", r"\[service\] clock = 'fast': must be one of \['realtime', 'lockstep'\]"),
        ("[service]\nspeed = 1\n", r"unknown key 'speed' in \[service\]"),
        ("[servcie]\nrate_hz = 1\n", r"unknown section \[servcie\]"),
        ("[zenoh]\nlisten = 'tcp/1.2.3.4:1'\n", r"\[zenoh\] listen = 'tcp/1.2.3.4:1': must be a list"),
        ("[service]\nworkspace_min = [0, 0]\n", r"must be a list of 3 finite numbers"),
        ("[service]\nworkspace_min = [1, 1, 1]\n", r"workspace_min .* must be below workspace_max"),
        ("[sim]\ngui = 'yes'\n", r"\[sim\] gui = 'yes': must be true or false"),
        ("[service]\ncpu_affinity = [-1]\n", r"cpu_affinity = \[-1\]: must be a list of integers >= 0"),
        ("[service]\ncpu_affinity = ['1']\n", r"must be a list of integers >= 0"),
        ("rate_hz = 3\n", r"must be a \[section\]"),
        ("[service\n", r"not valid TOML"),
    ],
)
def test_invalid_files_are_refused_naming_the_key_and_range(tmp_path, text, message):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ConfigError, match=message):
        load_config(path, environ={})


def test_bad_environment_variable_is_named():
    with pytest.raises(ConfigError, match=r"CDS_SERVICE_RATE_HZ: \[service\] rate_hz = 'fast'"):
        load_config(environ={"CDS_SERVICE_RATE_HZ": "fast"})


def test_cpu_lists_from_the_environment():
    for raw, cpus in (("1", [1]), ("0,1", [0, 1]), ("[0, 1]", [0, 1])):
        assert load_config(environ={"CDS_SERVICE_CPU_AFFINITY": raw}).service.cpu_affinity == cpus
    with pytest.raises(ConfigError, match="CDS_SERVICE_CPU_AFFINITY: .* must be a list of integers >= 0"):
        load_config(environ={"CDS_SERVICE_CPU_AFFINITY": "one"})


def test_missing_file_is_named(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.toml")


def test_defaults_toml_round_trips_and_documents_every_option(tmp_path):
    text = defaults_toml()
    path = tmp_path / "defaults.toml"
    path.write_text(text)
    assert load_config(path, environ={}).to_dict() == Config().to_dict()
    n_options = sum(len(v) for v in Config().to_dict().values())
    assert text.count("\n# ") >= n_options


def test_the_configuration_page_lists_the_current_defaults():
    from pathlib import Path

    page = (Path(__file__).resolve().parents[1] / "docs" / "configuration.md").read_text()
    assert defaults_toml() in page
