"""The base of every settings model: CLI flags over ``HGCR_*`` environment variables over a settings file.

``--config FILE`` (or ``HGCR_CONFIG``) names a TOML or JSON file whose keys are the model's field names
(``lambda_bc = 5.0``, a ``[htsk]`` table for nested models). Nested fields take ``__`` in variables
(``HGCR_HTSK__RULES=12``) and ``.`` in flags (``--htsk.rules 12``); a yes/no setting is a bare flag
(``--bc-on-ties``, ``--no-stop``), a yes/no variable takes true or false.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from types import UnionType
from typing import Any, TypeVar, Union, get_args, get_origin

from pydantic import Field, ValidationError
from pydantic.fields import FieldInfo
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

S = TypeVar("S", bound=BaseSettings)


class SettingsFileSource(PydanticBaseSettingsSource):
    """The file named by ``config`` in the sources above it (flags, environment), lowest priority."""

    def get_field_value(self, field: FieldInfo, field_name: str) -> tuple[Any, str, bool]:  # pragma: no cover
        return None, field_name, False  # __call__ reads the whole file at once

    def __call__(self) -> dict[str, Any]:
        path = self.current_state.get("config")
        if not path:
            return {}
        return read_settings_file(Path(path), set(self.settings_cls.model_fields))


def read_settings_file(path: Path, fields: set[str] | None = None) -> dict[str, Any]:
    """The mapping in a TOML (``.toml``) or JSON file; ValueError naming the file and what is wrong."""
    if not path.is_file():
        raise ValueError(f"settings file {path} does not exist")
    try:
        data = tomllib.loads(path.read_text()) if path.suffix == ".toml" else json.loads(path.read_text())
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"settings file {path} is not valid {'TOML' if path.suffix == '.toml' else 'JSON'}: {e}") from None
    if not isinstance(data, dict):
        raise ValueError(f"settings file {path} must hold a mapping of setting names to values")
    unknown = sorted(set(data) - fields) if fields is not None else []
    if unknown:
        raise ValueError(f"settings file {path}: unknown setting(s) {', '.join(unknown)}")
    return data


class Settings(BaseSettings):
    """Flags > ``HGCR_*`` variables > ``--config`` file > defaults."""

    model_config = SettingsConfigDict(env_prefix="HGCR_", env_nested_delimiter="__", extra="ignore",
                                      use_attribute_docstrings=True, cli_implicit_flags=True)
    """A yes/no setting is a bare flag on the command line: ``--resume``, ``--no-stop``."""

    config: Path | None = Field(None, description="TOML or JSON file of these settings (flags and environment "
                                "variables override it).")

    @classmethod
    def settings_customise_sources(cls, settings_cls: type[BaseSettings], init_settings: PydanticBaseSettingsSource,
                                   env_settings: PydanticBaseSettingsSource, dotenv_settings: PydanticBaseSettingsSource,
                                   file_secret_settings: PydanticBaseSettingsSource):
        return init_settings, env_settings, SettingsFileSource(settings_cls)


def from_command_line(settings_cls: type[S], prog: str, argv: list[str]) -> tuple[S, bool]:
    """``settings_cls`` from a command line (kebab-case flags over ``HGCR_*`` over ``--config``), and
    whether it asked for ``--json``; bad settings are a ValueError of one line naming the flags
    (`settings_problem`). Every service and one-shot command parses its arguments here."""
    as_json = "--json" in argv
    try:
        rest, lists = take_list_flags(settings_cls, [a for a in argv if a != "--json"])
        given: dict[str, Any] = dict(lists)  # init values: above every source, as flags are
        settings = settings_cls(_cli_parse_args=rest, _cli_kebab_case=True, _cli_prog_name=prog,
                                _cli_exit_on_error=False, **given)
    except ValueError as e:  # pydantic's ValidationError and the CLI's SettingsError are ValueErrors
        raise ValueError(f"{prog}: {settings_problem(e)}") from None
    return settings, as_json


def take_list_flags(settings_cls: type[BaseSettings], argv: list[str]) -> tuple[list[str], dict[str, list[str]]]:
    """Every value of a repeatable (list) flag, each kept whole, and the arguments left. pydantic-settings
    splits a list flag's value at commas and reads brackets as JSON, so ``--env
    learner:HGCR_PRELOAD=["a.mcap"]`` or a path with a comma would arrive in pieces; one occurrence of
    the flag is one item here (``--demos a.mcap --demos b.mcap``, ``--env=NAME=VALUE``), and a value that is
    a whole JSON list gives its items (``--await-workers '[]'``: none)."""
    flags = {"--" + name.replace("_", "-"): name for name, f in settings_cls.model_fields.items()
             if _is_list(f.annotation)}
    rest: list[str] = []
    lists: dict[str, list[str]] = {}
    i = 0
    while i < len(argv):
        flag, eq, value = argv[i].partition("=")
        if flag in flags:
            if not eq:
                if i + 1 == len(argv):
                    raise ValueError(f"{flag}: expected a value")
                value, i = argv[i + 1], i + 1
            listed = _json_list(value)
            lists.setdefault(flags[flag], []).extend([value] if listed is None else listed)
        else:
            rest.append(argv[i])
        i += 1
    return rest, lists


def _json_list(value: str) -> list[Any] | None:
    """The items of a value that is a whole JSON list (``--await-workers '[]'``, ``--demos '["a", "b"]'``:
    pydantic-settings' own list form), else None: the value is one item."""
    if not value.lstrip().startswith("["):
        return None
    try:
        parsed = json.loads(value)
    except json.JSONDecodeError:
        return None
    return parsed if isinstance(parsed, list) else None


def _is_list(annotation: Any) -> bool:
    """``list[X]`` or ``list[X] | None``."""
    if get_origin(annotation) is list:
        return True
    return get_origin(annotation) in (Union, UnionType) and any(get_origin(a) is list for a in get_args(annotation))


def settings_problem(e: Exception) -> str:
    """A settings error in one line that names each flag at fault (pydantic's own text spans lines
    and links its documentation)."""
    if not isinstance(e, ValidationError):
        return str(e).removeprefix("error parsing CLI: ")
    parts = []
    for err in e.errors():
        where = "--" + ".".join(str(p).replace("_", "-") for p in err["loc"] if not isinstance(p, int)) \
            + "".join(f"[{p}]" for p in err["loc"] if isinstance(p, int)) if err["loc"] else ""  # --only[0], --inner[1]
        msg = err["msg"].removeprefix("Value error, ")
        got = "" if err["type"] == "missing" else f" (got {err['input']!r})"
        parts.append(f"{where}: {msg}{got}" if where else msg)
    return "; ".join(parts)
