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


def test_a_robot_profile_gives_its_options_under_the_file_the_environment_and_the_flags(tmp_path):
    assert load_config(environ={}).service.task_frame_yaw_deg == 180.0  # the iCub's default
    panda = load_config(overrides={"robot.profile": "panda"}, environ={})
    assert (panda.service.task_frame_yaw_deg, panda.service.robot_id, panda.sim.position_gain) == (0.0, "panda", 0.03)
    assert load_config(environ={"CDS_ROBOT_PROFILE": "panda"}).service.robot_id == "panda"
    path = tmp_path / "c.toml"
    path.write_text('[robot]\nprofile = "panda"\n[service]\ntask_frame_yaw_deg = 90.0\n')
    assert load_config(path, environ={}).service.task_frame_yaw_deg == 90.0  # the file over the profile
    assert load_config(path, environ={}).service.robot_id == "panda"  # the profile over the defaults
    flags = load_config(path, overrides={"service.robot_id": "arm2"}, environ={"CDS_SERVICE_TASK_FRAME_YAW_DEG": "45"})
    assert (flags.service.robot_id, flags.service.task_frame_yaw_deg) == ("arm2", 45.0)


def test_a_profile_config_key_that_is_not_an_option_is_refused_naming_it(tmp_path):
    from cds_service.kinematics.profile import load_profile

    bad = tmp_path / "robot.toml"
    bad.write_text(load_profile("panda").path.read_text().replace('"sim.position_gain"', '"sim.positon_gain"'))
    with pytest.raises(ConfigError, match="unknown key 'positon_gain' in \\[sim\\]"):
        load_config(overrides={"robot.profile": str(bad)}, environ={})
    bad.write_text('[config]\n"robot.profile" = "icub"\n')
    with pytest.raises(ConfigError, match=r'config.robot.profile: not a "section.key"'):
        load_config(overrides={"robot.profile": str(bad)}, environ={})
    with pytest.raises(ConfigError, match=r"\[robot\] profile = 'nao': cannot read"):
        load_config(overrides={"robot.profile": "nao"}, environ={})


def test_a_file_with_several_mistakes_names_every_one_in_one_error_with_the_nearest_key(tmp_path):
    path = tmp_path / "cds.toml"
    path.write_text('[service]\nintial_grasp = "pinch"\nrate_hz = -5\n[sim]\npositon_gain = 1\n[servce]\nx = 1\n')
    with pytest.raises(ConfigError) as err:
        load_config(path, environ={})
    lines = str(err.value).splitlines()
    assert lines[0] == f"{path}: 4 problems:"
    assert lines[1:] == [
        "  unknown key 'intial_grasp' in [service]: did you mean 'initial_grasp'?",
        "  [service] rate_hz = -5.0: must be in [1, 2000]",
        "  unknown key 'positon_gain' in [sim]: did you mean 'position_gain'?",
        "  unknown section [servce]: did you mean 'service'?",
    ]
