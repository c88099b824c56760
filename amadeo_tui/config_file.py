"""The user's config file: defaults for ``run`` and ``console``, set once.

A TOML file at the platform's config location (``config_path``: ``$AMADEO_CONFIG``, else
``~/.config/amadeo/config.toml`` on Linux, ``~/Library/Application Support/amadeo`` on
macOS, ``%APPDATA%\\amadeo`` on Windows). Its top-level keys are defaults for both
commands; a ``[run]`` or ``[console]`` table sets them for that command alone. An
``AMADEO_*`` environment variable overrides the file, and a flag overrides both:

    flag > environment variable > [command] table > top-level key > built-in default

``amadeo config`` shows what each command gets and from where. A file that does not
parse, an unknown key or table, a value of the wrong type or out of range is refused
with one line naming the file and the key.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

ENV_FILE = "AMADEO_CONFIG"
"""The environment variable that names the config file (over the platform's place)."""

COMMANDS = ("run", "console")
"""The commands whose defaults the file sets."""


class ConfigError(ValueError):
    """A config file or an ``AMADEO_*`` variable that cannot be used; one line."""


def _period(value: object) -> str | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return "must be a number"
    return None if math.isfinite(value) and 1.0 <= value <= 50.0 else "must be 1-50 (ms)"


def _text(value: object) -> str | None:
    if not isinstance(value, str):
        return "must be a string"
    return None if value.strip() else "must not be empty"


_TRUTHS = {"1": True, "true": True, "yes": True, "on": True, "0": False, "false": False,
           "no": False, "off": False}  # fmt: skip
"""What a boolean variable may say (click reads the same words)."""


def _flag(value: object) -> str | None:
    return None if isinstance(value, bool) else "must be true or false"


def _prefix(value: object) -> str | None:
    if not isinstance(value, str):
        return "must be a string"
    if len(value) > 32 or any(not c.isprintable() or c.isspace() for c in value):
        return "must be at most 32 printable characters, no spaces"
    return None


@dataclass(frozen=True)
class Key:
    """One setting: its name in the file, the commands' parameter, its variable."""

    name: str
    param: str
    env: str
    check: Callable[[object], str | None]
    """None for a usable value, else what is wrong with it."""
    help: str
    number: bool = False
    """An environment variable's text is read as a number."""
    boolean: bool = False
    """An environment variable's text is read as true or false (1/0, yes/no, on/off)."""


KEYS = (
    Key("device", "device", "AMADEO_DEVICE", _text, "device URL (sim, emulator, udp://HOST:PORT)"),
    Key("out", "out_dir", "AMADEO_OUT", _text, "folder for the recordings"),
    Key("period_ms", "period_ms", "AMADEO_PERIOD_MS", _period, "control period, ms", True),
    Key(
        "patient_id_prefix",
        "patient_id_prefix",
        "AMADEO_PATIENT_ID_PREFIX",
        _prefix,
        "put before every --patient-id (a site's code)",
    ),
    Key("lsl", "lsl", "AMADEO_LSL", _flag, "stream over Lab Streaming Layer", boolean=True),
    Key("foxglove", "foxglove", "AMADEO_FOXGLOVE", _text, "serve live to Foxglove on HOST:PORT"),
)
BY_NAME = {key.name: key for key in KEYS}


def env_var(name: str) -> str:
    """The environment variable of the setting ``name``."""
    return BY_NAME[name].env


def config_path(environ: Mapping[str, str] = os.environ) -> Path:
    """``$AMADEO_CONFIG``, else ``config.toml`` in the platform's config folder."""
    if environ.get(ENV_FILE):
        return Path(environ[ENV_FILE]).expanduser()
    import typer

    return Path(typer.get_app_dir("amadeo")) / "config.toml"


@dataclass(frozen=True)
class UserConfig:
    """A config file as read: where it is, whether it exists, its values."""

    path: Path
    found: bool
    common: Mapping[str, object] = field(default_factory=dict)
    """The top-level keys: defaults of every command."""
    commands: Mapping[str, Mapping[str, object]] = field(default_factory=dict)
    """The ``[run]`` and ``[console]`` tables."""

    def value(self, command: str, name: str) -> tuple[object, str] | None:
        """The file's value of ``name`` for ``command`` and where it is set, if it is."""
        own = self.commands.get(command, {})
        if name in own:
            return own[name], f"[{command}]"
        if name in self.common:
            return self.common[name], "file"
        return None

    def default_map(self) -> dict[str, dict[str, object]]:
        """click's ``default_map``: per command, its parameters' defaults from the file."""
        found: dict[str, dict[str, object]] = {}
        for command in COMMANDS:
            for key in KEYS:
                got = self.value(command, key.name)
                if got is not None:
                    found.setdefault(command, {})[key.param] = got[0]
        return found


def _checked(table: Mapping[str, object], where: str, path: Path) -> dict[str, object]:
    values: dict[str, object] = {}
    for name, value in table.items():
        if name not in BY_NAME:
            known = ", ".join(BY_NAME)
            raise ConfigError(f"{path}: unknown key {where}{name!r} (known: {known})")
        problem = BY_NAME[name].check(value)
        if problem is not None:
            raise ConfigError(f"{path}: {where}{name} {problem}, not {value!r}")
        values[name] = value
    return values


def load(path: Path) -> UserConfig:
    """The file at ``path`` (none there: no values), checked whole."""
    import tomllib

    try:
        text = path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        return UserConfig(path, False)
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not UTF-8 text") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    tables = {name: data.pop(name) for name in COMMANDS if isinstance(data.get(name), dict)}
    commands = {name: _checked(table, f"[{name}] ", path) for name, table in tables.items()}
    return UserConfig(path, True, _checked(data, "", path), commands)


def environment(environ: Mapping[str, str] = os.environ) -> dict[str, str]:
    """The ``AMADEO_*`` settings set in ``environ``, each checked (a ConfigError names the
    variable)."""
    found = {}
    for key in KEYS:
        text = environ.get(key.env)
        if text is None:
            continue
        value: object = text
        if key.number:
            try:
                value = float(text)
            except ValueError:
                raise ConfigError(f"{key.env} must be a number, not {text!r}") from None
        if key.boolean:
            if text.strip().lower() not in _TRUTHS:
                raise ConfigError(f"{key.env} must be true or false, not {text!r}")
            value = _TRUTHS[text.strip().lower()]
        problem = key.check(value)
        if problem is not None:
            raise ConfigError(f"{key.env} {problem}, not {text!r}")
        found[key.name] = text
    return found


def with_prefix(prefix: str, patient_id: str) -> str:
    """The recorded patient id: ``prefix`` before it, unless it already starts with it or
    no id was given (``unassigned`` stays so)."""
    if not prefix or patient_id == "unassigned" or patient_id.startswith(prefix):
        return patient_id
    return prefix + patient_id


TEMPLATE = """\
# amadeo's defaults for `run` and `console`. An AMADEO_* environment variable overrides a
# value here, a flag overrides both; `amadeo config` shows what each command gets.
# Top-level keys are for both commands; a [run] or [console] table for that one alone.

# device = "emulator"          # sim, emulator, udp://HOST:PORT      (AMADEO_DEVICE)
# out = "sessions"             # folder for the recordings          (AMADEO_OUT)
# period_ms = 10               # control period, 1-50 ms            (AMADEO_PERIOD_MS)
# patient_id_prefix = ""       # put before every --patient-id      (AMADEO_PATIENT_ID_PREFIX)
# lsl = false                  # stream over Lab Streaming Layer    (AMADEO_LSL)
# foxglove = "127.0.0.1:8765"  # serve live to Foxglove              (AMADEO_FOXGLOVE)

# [console]
# device = "udp://192.168.0.20:5005"   # the robot, for the console only
"""
"""What ``amadeo config --init`` writes: every key, commented out."""
