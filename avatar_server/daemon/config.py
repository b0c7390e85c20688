"""The daemon's configuration: a TOML file read once into a frozen dataclass tree.

``load_config(path)`` does all the fallible work up front (docs/style.md section 7):
every key is checked, unknown keys are errors, relative paths are resolved against the
config file's folder, and a mistake raises :class:`ConfigError` naming the file, the
key and what was expected. ``default_config()`` is the built-in scene that ``serve``
runs without ``--config``: the bundled recordings, looping. The schema is documented in
docs/config.md, with a commented example in examples/avatar-server.toml.

Pure: no event loop, no sockets, no clock.
"""

from __future__ import annotations

import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..sensors import Role
from ..skeleton import BodyDimensions
from ..solvers import DEFAULT_SOLVER, SOLVERS

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
TICK_POLICIES = ("input", "fixed")
SOLVE_ON = ("thread", "loop")
LOG_FORMATS = ("text", "json")
LOG_LEVELS = ("debug", "info", "warning", "error")


class ConfigError(InputError):
    """A config file is unreadable or has a wrong key or value; the message names both."""


DEVICE_KINDS = ("fastrak", "flock", "liberty", "hydra")
HEMISPHERE_NAMES = ("forward", "aft", "right", "left", "lower", "upper")


@dataclass(frozen=True)
class DeviceConfig:
    """One tracker device of an avatar (docs/config.md, ``[[avatar.source.devices]]``).

    kind: one of :data:`DEVICE_KINDS`. port: serial device path or pyserial URL (hydra: the
    HID path, None = the first Hydra found). stations: (station, role) pairs: FASTRAK and
    LIBERTY station numbers, Flock FBB addresses, Hydra 1 = left controller, 2 = right.
    hemisphere: a name of :data:`HEMISPHERE_NAMES` or an (x, y, z) vector in the
    transmitter's axes (FASTRAK, LIBERTY). origin_m / turned_deg: where the transmitter
    (Hydra: the base) is in our world and its heading. unit: "in" or "cm" on the wire
    (FASTRAK, LIBERTY). binary: FASTRAK binary output. model: LIBERTY "liberty", "patriot"
    or "latus". range_in: Flock position full scale. filter: run the hemisphere-flip and
    jump filter (docs/devices.md 1.2) with max_speed_m_s. watchdog_s: silence that marks
    the device lost. reconnect_s: (first, max) backoff. startup_time_scale: multiplies the
    startup waits (1 for hardware; emulators answer at once).
    """

    kind: str
    port: str | None
    stations: tuple[tuple[int, Role], ...]
    baud: int = 115200
    hemisphere: str | tuple[float, float, float] = "lower"
    origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turned_deg: float = 0.0
    unit: str = "in"
    binary: bool = True
    model: str = "liberty"
    range_in: float = 36.0
    filter: bool = True
    max_speed_m_s: float = 15.0
    watchdog_s: float = 2.0
    reconnect_s: tuple[float, float] = (0.5, 10.0)
    startup_time_scale: float = 1.0

    @property
    def label(self) -> str:
        return f"{self.kind} {self.port or 'auto'}"


@dataclass(frozen=True)
class SourceConfig:
    """Where an avatar's four sensor streams come from.

    kind: "recording" (an .avrec file), "bvh" (a virtual actor synthesized from a clip)
    or "devices" (tracker hardware: ``devices``, one :class:`DeviceConfig` each).
    rate: playback speed (1 = real time). loop: start over at the end. seek_s: start
    this many seconds into the data. bvh_scale: metres per BVH unit (None: detected).
    For devices, path is the optional calibration recording whose body, mounts and
    floor the avatar uses (else the config's body and typical mounts).
    """

    kind: str
    path: Path | None = None
    rate: float = 1.0
    loop: bool = True
    seek_s: float = 0.0
    bvh_scale: float | None = None
    devices: tuple[DeviceConfig, ...] = ()


@dataclass(frozen=True)
class AvatarConfig:
    """One avatar: its name (unique, the wire's avatar label), solver, body and source.

    body: dimensions to build the skeleton from (None: the source's own body).
    """

    name: str
    source: SourceConfig
    solver: str = DEFAULT_SOLVER
    body: BodyDimensions | None = None


@dataclass(frozen=True)
class TickConfig:
    """When the solve loop runs. policy "input": as soon as new samples arrived, at most
    rate_hz; "fixed": at rate_hz on the clock. Missed ticks are skipped, never queued.
    solve_on "loop": solve and encode on the event loop's own thread (no thread hand-offs;
    measured faster, benchmarks/serve.py and trackers.py); "thread": on a worker thread (the
    event loop keeps serving sockets meanwhile, where numpy lets go of the GIL)."""

    rate_hz: float = 120.0
    policy: str = "input"
    solve_on: str = "loop"


@dataclass(frozen=True)
class RecordConfig:
    """Record every raw sample received while serving into path; fsync every fsync_interval_s."""

    path: Path
    fsync_interval_s: float = 1.0


@dataclass(frozen=True)
class LimitsConfig:
    """Resource limits. max_message_bytes caps one incoming message; ping_* is the
    keepalive; write_limit_bytes is a connection's write-buffer high-water mark and
    send_buffer_bytes its kernel socket send buffer (SO_SNDBUF; together they bound
    how many stale bytes a slow client can have queued); max_rate_hz caps what a
    client may ask for with set-rate."""

    max_clients: int = 256
    max_message_bytes: int = 4096
    ping_interval_s: float = 10.0
    ping_timeout_s: float = 10.0
    write_limit_bytes: int = 65536
    send_buffer_bytes: int = 65536
    max_rate_hz: float = 240.0


@dataclass(frozen=True)
class AuthConfig:
    """token: what control messages (context, calibrate) must carry; None: control is
    refused. origins: allowed Origin headers (None: any, including none)."""

    token: str | None = None
    origins: tuple[str, ...] | None = None


@dataclass(frozen=True)
class ServerConfig:
    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    pid_file: Path | None = None
    shutdown_timeout_s: float = 5.0
    log_level: str = "info"
    log_format: str = "text"


@dataclass(frozen=True)
class Config:
    """The whole daemon configuration. source: the file it came from (None: built in)."""

    server: ServerConfig = field(default_factory=ServerConfig)
    avatars: tuple[AvatarConfig, ...] = ()
    tick: TickConfig = field(default_factory=TickConfig)
    record: RecordConfig | None = None
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    auth: AuthConfig = field(default_factory=AuthConfig)
    source: Path | None = None

    def with_overrides(self, *, host: str | None = None, port: int | None = None,
                       pid_file: Path | None = None, record: Path | None = None) -> Config:
        """The config with command-line flags applied (a flag wins over the file)."""
        server = self.server
        if host is not None:
            server = replace(server, host=host)
        if port is not None:
            server = replace(server, port=port)
        if pid_file is not None:
            server = replace(server, pid_file=pid_file)
        rec = self.record
        if record is not None:
            rec = RecordConfig(record, rec.fsync_interval_s if rec else 1.0)
        return replace(self, server=server, record=rec)


# --- the built-in scene ---------------------------------------------------------------------


def default_config() -> Config:
    """The scene ``serve`` runs with no config: every bundled recording as a looping
    avatar, plus a second walker half a loop behind the first (with the natural solver
    all of them, of three bodies, are solved in one batch)."""
    from ..offline import DEFAULT_RECORDING, bundled_recordings_dir

    folder = bundled_recordings_dir()
    avatars = []
    for path in sorted(folder.glob("*.avrec")):
        avatars.append(AvatarConfig(path.stem, SourceConfig("recording", path)))
        if path.name == DEFAULT_RECORDING:
            avatars.append(AvatarConfig(path.stem + "_2", SourceConfig("recording", path, seek_s=4.0)))
    if not avatars:
        raise ConfigError(f"no bundled recordings in {folder}; reinstall or pass --config")
    return Config(avatars=tuple(avatars))


# --- reading a file -------------------------------------------------------------------------


def load_config(path: str | os.PathLike) -> Config:
    """Read and check a TOML config file; any mistake raises :class:`ConfigError`."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except OSError as e:
        raise ConfigError(f"{path}: cannot read the config: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    return config_from_dict(data, path)


def config_from_dict(data: Mapping[str, Any], path: Path | None = None) -> Config:
    """The config a parsed TOML document describes; path names the file in errors and
    anchors relative paths (None: the current folder)."""
    name = str(path) if path is not None else "<config>"
    base = path.resolve().parent if path is not None else Path.cwd()
    root = _Table(data, name, "")
    server = _server(root.table("server"), base)
    tick = _tick(root.table("tick"))
    record = _record(root.table("record", optional=True), base)
    limits = _limits(root.table("limits"))
    auth = _auth(root.table("auth"))
    avatars = tuple(_avatar(t, base) for t in root.tables("avatar"))
    root.done()
    ports: dict[str, str] = {}
    for i, a in enumerate(avatars):
        for d in a.source.devices:
            if d.port is None or "://" in d.port:
                continue
            if d.port in ports:
                raise ConfigError(f"{name}: avatar[{i}].source.devices: port {d.port} is also used by "
                                  f"{ports[d.port]}; expected each port once (one device serves one avatar)")
            ports[d.port] = f"avatar {a.name!r}"
    names = [a.name for a in avatars]
    for i, n in enumerate(names):
        if n in names[:i]:
            raise ConfigError(f"{name}: avatar[{i}].name: {n!r} is used twice; expected unique names")
    if not avatars:
        raise ConfigError(f"{name}: avatar: no [[avatar]] tables; expected at least one avatar")
    return Config(server, avatars, tick, record, limits, auth, path)


class _Table:
    """One TOML table being read: typed getters that remember which keys were used."""

    def __init__(self, data: Any, file: str, where: str) -> None:
        if not isinstance(data, Mapping):
            raise ConfigError(f"{file}: {where or 'the top level'}: expected a table, got {_kind(data)}")
        self.data, self.file, self.where, self.used = data, file, where, set()

    def key(self, k: str) -> str:
        return f"{self.where}.{k}" if self.where else k

    def error(self, k: str, expected: str, got: Any = None, *, show: bool = True) -> ConfigError:
        tail = f", got {got!r}" if show else ""
        return ConfigError(f"{self.file}: {self.key(k)}: expected {expected}{tail}")

    def get(self, k: str, kinds: tuple[type, ...], expected: str, default: Any = None) -> Any:
        self.used.add(k)
        if k not in self.data:
            return default
        v = self.data[k]
        if not isinstance(v, kinds) or (isinstance(v, bool) and bool not in kinds):
            raise self.error(k, expected, v)
        return v

    def string(self, k: str, default: str | None = None, choices: tuple[str, ...] | None = None) -> str | None:
        v = self.get(k, (str,), "a string" if not choices else f"one of {', '.join(choices)}", default)
        if choices and v is not None and v not in choices:
            raise self.error(k, f"one of {', '.join(choices)}", v)
        return v

    def number(self, k: str, default: float | None, *, low: float = -math.inf, high: float = math.inf,
               low_open: bool = False) -> float | None:
        rng = f"a number {'>' if low_open else '>='} {low:g}" + (f" and <= {high:g}" if high < math.inf else "")
        v = self.get(k, (int, float), rng, default)
        if v is None:
            return None
        v = float(v)
        if not math.isfinite(v) or v < low or (low_open and v == low) or v > high:
            raise self.error(k, rng, v)
        return v

    def integer(self, k: str, default: int, *, low: int, high: int) -> int:
        v = self.get(k, (int,), f"an integer from {low} to {high}", default)
        if not low <= v <= high:
            raise self.error(k, f"an integer from {low} to {high}", v)
        return v

    def boolean(self, k: str, default: bool) -> bool:
        return self.get(k, (bool,), "true or false", default)

    def path(self, k: str, base: Path) -> Path | None:
        v = self.string(k)
        if v is None:
            return None
        if not v:
            raise self.error(k, "a non-empty path", v)
        p = Path(os.path.expanduser(v))
        return p if p.is_absolute() else base / p

    def table(self, k: str, optional: bool = False) -> _Table | None:
        self.used.add(k)
        if k not in self.data:
            return None if optional else _Table({}, self.file, self.key(k))
        return _Table(self.data[k], self.file, self.key(k))

    def tables(self, k: str) -> list[_Table]:
        self.used.add(k)
        v = self.data.get(k, [])
        if isinstance(v, Mapping):
            v = [v]
        if not isinstance(v, list):
            raise self.error(k, f"an array of tables ([[{self.key(k)}]])", v)
        return [_Table(t, self.file, f"{self.key(k)}[{i}]") for i, t in enumerate(v)]

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            known = ", ".join(sorted(self.used))
            raise ConfigError(f"{self.file}: {self.key(unknown[0])}: unknown key; expected one of {known}")


def _kind(v: Any) -> str:
    return {dict: "a table", list: "an array", str: "a string", bool: "a boolean"}.get(type(v), type(v).__name__)


def _server(t: _Table, base: Path) -> ServerConfig:
    out = ServerConfig(
        host=t.string("host", DEFAULT_HOST),
        port=t.integer("port", DEFAULT_PORT, low=0, high=65535),
        pid_file=t.path("pid_file", base),
        shutdown_timeout_s=t.number("shutdown_timeout_s", 5.0, low=0.0, high=300.0),
        log_level=t.string("log_level", "info", LOG_LEVELS),
        log_format=t.string("log_format", "text", LOG_FORMATS),
    )
    t.done()
    return out


def _tick(t: _Table) -> TickConfig:
    out = TickConfig(t.number("rate_hz", 120.0, low=0.0, high=1000.0, low_open=True),
                     t.string("policy", "input", TICK_POLICIES),
                     t.string("solve_on", "loop", SOLVE_ON))
    t.done()
    return out


def _record(t: _Table | None, base: Path) -> RecordConfig | None:
    if t is None:
        return None
    p = t.path("path", base)
    if p is None:
        raise t.error("path", "the recording file to write (a string)", show=False)
    out = RecordConfig(p, t.number("fsync_interval_s", 1.0, low=0.0, high=3600.0))
    t.done()
    return out


def _limits(t: _Table) -> LimitsConfig:
    out = LimitsConfig(
        max_clients=t.integer("max_clients", 256, low=1, high=100_000),
        max_message_bytes=t.integer("max_message_bytes", 4096, low=64, high=1 << 24),
        ping_interval_s=t.number("ping_interval_s", 10.0, low=0.0, high=3600.0, low_open=True),
        ping_timeout_s=t.number("ping_timeout_s", 10.0, low=0.0, high=3600.0, low_open=True),
        write_limit_bytes=t.integer("write_limit_bytes", 65536, low=1024, high=1 << 26),
        send_buffer_bytes=t.integer("send_buffer_bytes", 65536, low=1024, high=1 << 26),
        max_rate_hz=t.number("max_rate_hz", 240.0, low=0.0, high=10_000.0, low_open=True),
    )
    t.done()
    return out


def _auth(t: _Table) -> AuthConfig:
    token = t.string("token")
    env = t.string("token_env")
    if token is not None and env is not None:
        raise t.error("token_env", "either token or token_env, not both", show=False)
    if env is not None:
        token = os.environ.get(env)
        if not token:
            raise t.error("token_env", f"the environment variable {env} to hold the token; it is unset or empty",
                          show=False)
    if token is not None and len(token) < 8:
        raise t.error("token", "a token of at least 8 characters", show=False)
    origins = t.get("origins", (list,), "an array of origin strings, e.g. [\"https://lab.example\"]")
    if origins is not None and not all(isinstance(o, str) and o for o in origins):
        raise t.error("origins", "an array of non-empty strings", origins)
    t.done()
    return AuthConfig(token, tuple(origins) if origins is not None else None)


def _avatar(t: _Table, base: Path) -> AvatarConfig:
    name = t.string("name")
    if not name:
        raise t.error("name", "a non-empty string naming the avatar", name)
    solver = t.string("solver", DEFAULT_SOLVER, tuple(sorted(SOLVERS)))
    height = t.number("height_m", None, low=0.5, high=2.6)
    body_t = t.table("body", optional=True)
    body = None
    if body_t is not None:
        try:
            body = BodyDimensions.from_dict(dict(body_t.data))
        except (ValueError, TypeError) as e:
            raise ConfigError(f"{body_t.file}: {body_t.where}: {e}") from None
    if height is not None:
        if body is not None and body.height is not None:
            raise t.error("height_m", "either height_m or body.height, not both", show=False)
        body = replace(body or BodyDimensions(), height=height)
    src_t = t.table("source", optional=True)
    if src_t is None:
        raise t.error("source", "a [avatar.source] table with recording = ... or bvh = ...", show=False)
    source = _source(src_t, base)
    t.done()
    return AvatarConfig(name, source, solver, body)


def _source(t: _Table, base: Path) -> SourceConfig:
    kinds = [k for k in ("recording", "bvh", "devices") if k in t.data]
    if len(kinds) != 1:
        raise ConfigError(f"{t.file}: {t.where}: expected exactly one of recording = \"FILE.avrec\", "
                          f"bvh = \"CLIP.bvh\" or [[{t.key('devices')}]] tables, got {kinds or 'none'}")
    kind = kinds[0]
    if kind == "devices":
        return _devices_source(t, base)
    rate = t.number("rate", 1.0, low=0.0, high=100.0, low_open=True)
    loop = t.boolean("loop", True)
    seek = t.number("seek_s", 0.0, low=0.0)
    bvh_scale = t.number("bvh_scale", None, low=0.0, high=10.0, low_open=True)
    p = t.path(kind, base)
    if not p.is_file():
        raise t.error(kind, f"an existing {'.avrec' if kind == 'recording' else '.bvh'} file", str(p))
    if bvh_scale is not None and kind != "bvh":
        raise t.error("bvh_scale", "bvh_scale only with bvh = ...", show=False)
    t.done()
    return SourceConfig(kind, p, rate, loop, seek, bvh_scale)


def _devices_source(t: _Table, base: Path) -> SourceConfig:
    devs = t.tables("devices")
    if not devs:
        raise t.error("devices", "at least one [[...devices]] table (kind, port, stations)", show=False)
    calib = t.path("calibration", base)
    if calib is not None and not calib.is_file():
        raise t.error("calibration", "an existing .avrec file (its body, mounts and floor are used)", str(calib))
    devices = tuple(_device(d) for d in devs)
    t.done()
    seen: dict[Role, str] = {}
    for d, dt in zip(devices, devs, strict=True):
        for station, role in d.stations:
            if role in seen:
                raise ConfigError(f"{dt.file}: {dt.key('stations')}.{station}: the {role.label} sensor is already "
                                  f"given by {seen[role]}; expected each role once per avatar")
            seen[role] = f"{d.label} station {station}"
    missing = [r.label for r in Role if r not in seen]
    if missing:
        raise ConfigError(f"{t.file}: {t.key('devices')}: no station is the {', '.join(missing)} sensor; "
                          "expected the devices' stations to cover head, pelvis, left_hand and right_hand")
    return SourceConfig("devices", calib, devices=devices)


def _vector(t: _Table, k: str, default, expected: str):
    v = t.get(k, (list,), expected, None)
    if v is None:
        return default
    if len(v) != 3 or not all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x) for x in v):
        raise t.error(k, expected, v)
    return tuple(float(x) for x in v)


_MAX_STATION = {"fastrak": 4, "flock": 30, "liberty": 16, "hydra": 2}


def _device(t: _Table) -> DeviceConfig:
    kind = t.string("kind", None, DEVICE_KINDS)
    if kind is None:
        raise t.error("kind", f"one of {', '.join(DEVICE_KINDS)}", show=False)
    port = t.string("port")
    if kind != "hydra" and not port:
        raise t.error("port", "the serial port, e.g. \"/dev/ttyUSB0\" (or a pyserial URL)", port)
    st = t.table("stations", optional=True)
    if st is None or not st.data:
        raise t.error("stations", "a table of station -> role, e.g. { 1 = \"head\", 2 = \"pelvis\" }", show=False)
    top = _MAX_STATION[kind]
    stations = []
    for k, v in st.data.items():
        try:
            n = int(k)
        except ValueError:
            n = -1
        if not 1 <= n <= top:
            raise ConfigError(f"{st.file}: {st.key(str(k))}: expected a {kind} station number from 1 to {top}")
        try:
            role = Role.parse(v if isinstance(v, str) else repr(v))
        except ValueError as e:
            raise ConfigError(f"{st.file}: {st.key(str(k))}: {e}") from None
        stations.append((n, role))
    hemi_expected = f"one of {', '.join(HEMISPHERE_NAMES)} or an [x, y, z] vector in the transmitter's axes"
    hemi = t.get("hemisphere", (str, list), hemi_expected, "lower")
    if isinstance(hemi, str):
        if hemi not in HEMISPHERE_NAMES:
            raise t.error("hemisphere", hemi_expected, hemi)
    else:
        if kind == "flock":
            raise t.error("hemisphere", f"a Flock hemisphere name: one of {', '.join(HEMISPHERE_NAMES)}", hemi)
        hemi = _vector(t, "hemisphere", None, hemi_expected)
    origin = _vector(t, "origin_m", (0.0, 0.0, 0.0), "[x, y, z] in metres (the transmitter in our world)")
    reconnect = t.get("reconnect_s", (list,), "[first, max] seconds, first > 0, max >= first", None)
    if reconnect is not None:
        ok = (len(reconnect) == 2 and all(isinstance(x, int | float) and not isinstance(x, bool) for x in reconnect)
              and 0 < reconnect[0] <= reconnect[1] <= 3600)
        if not ok:
            raise t.error("reconnect_s", "[first, max] seconds, first > 0, max >= first", reconnect)
        reconnect = (float(reconnect[0]), float(reconnect[1]))
    range_in = t.number("range_in", 36.0, low=36.0, high=144.0)
    if range_in not in (36.0, 72.0, 144.0):
        raise t.error("range_in", "36, 72 or 144 (inches; 144 = extended range transmitter)", range_in)
    out = DeviceConfig(
        kind=kind, port=port, stations=tuple(sorted(stations)),
        baud=t.integer("baud", 115200, low=1200, high=4_000_000),
        hemisphere=hemi, origin_m=origin,
        turned_deg=t.number("turned_deg", 0.0, low=-360.0, high=360.0),
        unit=t.string("unit", "in", ("in", "cm")),
        binary=t.boolean("binary", True),
        model=t.string("model", "liberty", ("liberty", "patriot", "latus")),
        range_in=range_in,
        filter=t.boolean("filter", True),
        max_speed_m_s=t.number("max_speed_m_s", 15.0, low=0.0, high=1000.0, low_open=True),
        watchdog_s=t.number("watchdog_s", 2.0, low=0.05, high=60.0),
        reconnect_s=reconnect or (0.5, 10.0),
        startup_time_scale=t.number("startup_time_scale", 1.0, low=0.0, high=10.0, low_open=True),
    )
    t.done()
    return out
