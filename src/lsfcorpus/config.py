"""Load and validate a config file against the schema shared with the Snakemake workflow."""

from __future__ import annotations

from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from lsfcorpus.errors import InputError


def schema() -> dict:
    """The config JSON schema (``workflow/schemas/config.schema.yaml`` links to this file)."""
    text = resources.files("lsfcorpus").joinpath("schemas/config.schema.yaml").read_text()
    return yaml.safe_load(text)


def _fill_defaults(node: dict, sch: dict) -> None:
    for key, sub in sch.get("properties", {}).items():
        if key not in node and "default" in sub:
            node[key] = yaml.safe_load(yaml.safe_dump(sub["default"]))  # deep copy
        if isinstance(node.get(key), dict) and sub.get("type") == "object":
            _fill_defaults(node[key], sub)


def validate_config(config: dict[str, Any], path: str | Path | None = None) -> dict[str, Any]:
    """Validate ``config``, fill defaults, and return it; errors name the offending key."""
    import jsonschema

    sch = schema()
    validator = jsonschema.Draft202012Validator(sch)
    errors = sorted(validator.iter_errors(config), key=lambda e: list(e.absolute_path))
    if errors:
        err = errors[0]
        key = ".".join(str(p) for p in err.absolute_path) or "<top level>"
        if err.validator == "additionalProperties":
            allowed = sorted(err.schema.get("properties", {}))
            fix = f"check the spelling; allowed keys here: {', '.join(allowed)}"
        else:
            fix = f"see the key's description in {sch.get('title', 'the config schema')}"
            desc = err.schema.get("description")
            if desc:
                fix = f"expected: {desc}"
        raise InputError(path, key, err.message, fix)
    _fill_defaults(config, sch)
    return config


def load_config(path: str | Path) -> dict[str, Any]:
    """Read a YAML config file and validate it."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except FileNotFoundError:
        raise InputError(
            path, None, "config file not found", "give the path of a YAML config"
        ) from None
    except yaml.YAMLError as exc:
        raise InputError(path, None, f"not valid YAML ({exc})", "fix the YAML syntax") from None
    except UnicodeDecodeError as exc:
        raise InputError(path, None, f"not UTF-8 text (byte {exc.start})",
                         "save the config as UTF-8 text") from None
    except RecursionError:
        raise InputError(path, None, "nested too deeply to read",
                         "write the config as in config.yaml (keys, values, short lists)") from None
    except OSError as exc:
        raise InputError(path, None, f"cannot read the file ({exc.strerror})",
                         "check the path and permissions") from None
    if not isinstance(data, dict):
        raise InputError(path, None, "the config must be a mapping of keys", "see config.yaml")
    return validate_config(data, path)
