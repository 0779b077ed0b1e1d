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
from typing import Any, TypeVar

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

    config: Path | None = Field(None, description="TOML or JSON file of these settings (flags and HGCR_* "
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
        settings = settings_cls(_cli_parse_args=[a for a in argv if a != "--json"], _cli_kebab_case=True,
                                _cli_prog_name=prog, _cli_exit_on_error=False)
    except ValueError as e:  # pydantic's ValidationError and the CLI's SettingsError are ValueErrors
        raise ValueError(f"{prog}: {settings_problem(e)}") from None
    return settings, as_json


def settings_problem(e: Exception) -> str:
    """A settings error in one line that names each flag at fault (pydantic's own text spans lines
    and links its documentation)."""
    if not isinstance(e, ValidationError):
        return str(e).removeprefix("error parsing CLI: ")
    parts = []
    for err in e.errors():
        where = "--" + ".".join(str(p).replace("_", "-") for p in err["loc"]) if err["loc"] else ""
        msg = err["msg"].removeprefix("Value error, ")
        got = "" if err["type"] == "missing" else f" (got {err['input']!r})"
        parts.append(f"{where}: {msg}{got}" if where else msg)
    return "; ".join(parts)
