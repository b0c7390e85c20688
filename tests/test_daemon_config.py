"""The daemon's TOML config: every key checked, errors name the file, the key and what was expected."""

from __future__ import annotations

from pathlib import Path

import pytest

from avatar_server.daemon.config import (
    DEFAULT_HOST,
    DEFAULT_PORT,
    Config,
    ConfigError,
    default_config,
    load_config,
)
from avatar_server.offline import bundled_recordings_dir

REPO = Path(__file__).resolve().parent.parent
EXAMPLE = REPO / "examples" / "avatar-server.toml"
WALK = bundled_recordings_dir() / "cmu_131_01_walk_kneel.avrec"


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "server.toml"
    p.write_text(text, encoding="utf-8")
    return p


MINIMAL = f"""
[[avatar]]
name = "walker"
[avatar.source]
recording = "{WALK}"
"""


def test_minimal_config_gets_the_documented_defaults(tmp_path):
    cfg = load_config(write(tmp_path, MINIMAL))
    assert cfg.server.host == DEFAULT_HOST == "127.0.0.1"
    assert cfg.server.port == DEFAULT_PORT
    assert cfg.tick.policy == "input" and cfg.record is None and cfg.auth.token is None
    (a,) = cfg.avatars
    assert a.name == "walker" and a.solver == "natural" and a.body is None
    assert a.source.kind == "recording" and a.source.path == WALK and a.source.loop and a.source.rate == 1.0


def test_the_example_config_in_the_repo_loads(monkeypatch):
    monkeypatch.setenv("AVATAR_SERVER_TOKEN", "example-token-123")
    cfg = load_config(EXAMPLE)
    assert cfg.avatars and cfg.auth.token == "example-token-123"
    assert len({a.name for a in cfg.avatars}) == len(cfg.avatars)


def test_a_full_config_round_trips_every_section(tmp_path):
    cfg = load_config(write(tmp_path, f"""
[server]
host = "0.0.0.0"
port = 9000
pid_file = "run/avatar.pid"
shutdown_timeout_s = 2
log_format = "json"
[tick]
rate_hz = 90
policy = "fixed"
solve_on = "loop"
[record]
path = "sessions/{{avatar}}.avrec"
[limits]
max_clients = 10
max_message_bytes = 1024
[auth]
token = "s3cret-token"
origins = ["https://lab.example"]
[[avatar]]
name = "a"
solver = "paper"
height_m = 1.62
[avatar.body]
upper_arm = 0.3
[avatar.source]
recording = "{WALK}"
rate = 0.5
loop = false
seek_s = 1.5
"""))
    assert cfg.server.port == 9000 and cfg.server.pid_file == tmp_path / "run" / "avatar.pid"
    assert cfg.tick.rate_hz == 90 and cfg.tick.policy == "fixed" and cfg.tick.solve_on == "loop"
    assert cfg.record.path == tmp_path / "sessions" / "{avatar}.avrec"
    assert cfg.limits.max_clients == 10 and cfg.auth.origins == ("https://lab.example",)
    a = cfg.avatars[0]
    assert a.solver == "paper" and a.body.height == 1.62 and a.body.upper_arm == 0.3
    assert (a.source.rate, a.source.loop, a.source.seek_s) == (0.5, False, 1.5)


@pytest.mark.parametrize("text, key, expected", [
    ("[server]\nport = 70000\n", "server.port", "an integer from 0 to 65535"),
    ("[server]\nprot = 1\n", "server.prot", "unknown key"),
    ("[tick]\npolicy = \"sometimes\"\n", "tick.policy", "one of input, fixed"),
    ("[tick]\nsolve_on = \"gpu\"\n", "tick.solve_on", "one of thread, loop"),
    ("[tick]\nrate_hz = 0\n", "tick.rate_hz", "a number > 0"),
    ("[auth]\ntoken = \"short\"\n", "auth.token", "at least 8 characters"),
    ("[limits]\nmax_clients = \"many\"\n", "limits.max_clients", "an integer"),
    ("[record]\nfsync_interval_s = 1\n", "record.path", "the recording file to write"),
    ("colour = \"red\"\n", "colour", "unknown key"),
])
def test_a_wrong_key_names_the_file_the_key_and_what_was_expected(tmp_path, text, key, expected):
    p = write(tmp_path, text + MINIMAL)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert str(p) in msg and f"{key}:" in msg and expected in msg, msg


@pytest.mark.parametrize("avatar, key, expected", [
    ('name = "x"\nsolver = "magic"\n[avatar.source]\nrecording = "%s"', "avatar[0].solver", "one of natural, paper"),
    ('name = "x"\n[avatar.source]\nrecording = "missing.avrec"', "avatar[0].source.recording", "an existing .avrec"),
    ('name = "x"\n[avatar.source]\nrecording = "%s"\nbvh = "a.bvh"', "avatar[0].source", "exactly one of"),
    ('name = "x"\n[avatar.source]\nrecording = "%s"\nspeed = 2', "avatar[0].source.speed", "unknown key"),
    ('name = "x"\n[avatar.source]\nrecording = "%s"\nrate = -1', "avatar[0].source.rate", "a number > 0"),
    ('name = "x"\n[avatar.body]\nwingspan = 2\n[avatar.source]\nrecording = "%s"', "avatar[0].body",
     "unknown body dimension"),
    ('name = ""\n[avatar.source]\nrecording = "%s"', "avatar[0].name", "a non-empty string"),
    ('name = "x"', "avatar[0].source", "a [avatar.source] table"),
    ('name = "x"\n[avatar.source]\ndevices = "vive"', "avatar[0].source.devices", "an array of tables"),
    ('name = "x"\n[[avatar.source.devices]]\nkind = "fastrak"\nport = "/dev/x"\n'
     '[avatar.source.devices.stations]\n1 = "tail"',
     "avatar[0].source.devices[0].stations.1", "unknown sensor role"),
])
def test_avatar_mistakes_are_named_precisely(tmp_path, avatar, key, expected):
    p = write(tmp_path, "[[avatar]]\n" + avatar.replace("%s", str(WALK)) + "\n")
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert str(p) in msg and key in msg and expected in msg, msg


def test_duplicate_avatar_names_and_no_avatars_are_errors(tmp_path):
    with pytest.raises(ConfigError, match=r"avatar\[1\]\.name: 'walker' is used twice"):
        load_config(write(tmp_path, MINIMAL + MINIMAL))
    with pytest.raises(ConfigError, match="at least one avatar"):
        load_config(write(tmp_path, "[server]\nport = 1\n"))


def test_unreadable_and_non_toml_files_name_the_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read the config"):
        load_config(tmp_path / "nope.toml")
    p = write(tmp_path, "[server\n")
    with pytest.raises(ConfigError, match=f"{p}: not valid TOML"):
        load_config(p)


def test_token_from_the_environment(tmp_path, monkeypatch):
    p = write(tmp_path, '[auth]\ntoken_env = "AS_TEST_TOKEN"\n' + MINIMAL)
    monkeypatch.delenv("AS_TEST_TOKEN", raising=False)
    with pytest.raises(ConfigError, match="auth.token_env: expected the environment variable AS_TEST_TOKEN"):
        load_config(p)
    monkeypatch.setenv("AS_TEST_TOKEN", "from-the-env")
    assert load_config(p).auth.token == "from-the-env"


def test_relative_source_paths_are_relative_to_the_config_file(tmp_path):
    sub = tmp_path / "conf"
    sub.mkdir()
    (sub / "rec.avrec").write_bytes(WALK.read_bytes())
    p = sub / "s.toml"
    p.write_text('[[avatar]]\nname = "a"\n[avatar.source]\nrecording = "rec.avrec"\n')
    assert load_config(p).avatars[0].source.path == sub / "rec.avrec"


def test_config_is_frozen_and_flags_override_it(tmp_path):
    cfg = load_config(write(tmp_path, MINIMAL))
    with pytest.raises(AttributeError):
        cfg.server.port = 1  # type: ignore[misc]
    out = cfg.with_overrides(host="0.0.0.0", port=0, record=tmp_path / "r.avrec")
    assert (out.server.host, out.server.port, out.record.path) == ("0.0.0.0", 0, tmp_path / "r.avrec")
    assert cfg.server.port == DEFAULT_PORT  # the original is untouched


def test_the_default_scene_is_the_bundled_recordings_looping():
    cfg = default_config()
    assert isinstance(cfg, Config) and cfg.source is None
    assert len(cfg.avatars) >= 3
    assert all(a.source.kind == "recording" and a.source.loop for a in cfg.avatars)
    assert {a.source.path.parent for a in cfg.avatars} == {bundled_recordings_dir()}
