"""Load and validate a config file against the schema shared with the Snakemake workflow."""

from __future__ import annotations

import copy
import math
from functools import cache
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from lsfcorpus.errors import InputError


def schema() -> dict:
    """The config JSON schema (``workflow/schemas/config.schema.yaml`` links to this file)."""
    return copy.deepcopy(_schema())  # a copy: callers may change it


#: libyaml's parser where PyYAML was built with it: the schema is read at the start of every
#: ``lsfcorpus`` job: 0.015 s here against 0.068 s with the pure-Python parser (measured).
_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


@cache
def _schema() -> dict:
    text = resources.files("lsfcorpus").joinpath("schemas/config.schema.yaml").read_text()
    return yaml.load(text, Loader=_LOADER)  # a safe loader (C or Python)


def key_schema(key: str) -> dict:
    """The schema of one dotted config key (``"solve.s"``); a KeyError names an unknown key."""
    node = _schema()
    for part in key.split("."):
        props = node.get("properties", {})
        if part not in props:
            raise KeyError(f"{key!r} is not a config key (no {part!r} in the schema)")
        node = props[part]
    return node


def default(key: str) -> Any:
    """The default of a dotted config key, from the schema: the one place defaults are written.

    The CLI's options, the parameter dataclasses and the workflow all take their defaults from
    here, so a stage run by hand does what the workflow does with an empty config.
    """
    node = key_schema(key)
    if "default" not in node:
        raise KeyError(f"config key {key!r} has no default in the schema")
    value = node["default"]
    return list(value) if isinstance(value, list) else value


def _fill_defaults(node: dict, sch: dict) -> None:
    for key, sub in sch.get("properties", {}).items():
        if key not in node and "default" in sub:
            node[key] = copy.deepcopy(sub["default"])
        if isinstance(node.get(key), dict) and sub.get("type") == "object":
            _fill_defaults(node[key], sub)


#: The most values a config may expand to, aliases followed (config.yaml has about 250).
MAX_CONFIG_VALUES = 100_000


class _StrictLoader(yaml.SafeLoader):
    """YAML for configs: aliases only while the expanded document stays small (ten levels of
    ten aliases are 10^9 values, which the validation walks: 29 s and 2.2 GB, then a
    MemoryError; ``yaml.safe_dump`` itself writes aliases for a list used twice) and no key
    written twice (YAML keeps the last without a word)."""

    def construct_document(self, node: Any) -> Any:
        size: dict[int, int] = {}

        def expanded(n: Any) -> int:  # memoised per node: linear in the nodes, not the values
            if id(n) not in size:
                size[id(n)] = 0  # a recursive alias counts once
                kids = (n.value if isinstance(n, yaml.SequenceNode) else
                        [c for kv in n.value for c in kv] if isinstance(n, yaml.MappingNode)
                        else [])
                size[id(n)] = min(1 + sum(expanded(c) for c in kids), 10 * MAX_CONFIG_VALUES)
            return size[id(n)]

        if expanded(node) > MAX_CONFIG_VALUES:
            raise _ConfigYAMLError(
                f"its aliases expand to more than {MAX_CONFIG_VALUES:,} values",
                "write the values out: a config has a few hundred")
        return super().construct_document(node)

    def construct_mapping(self, node: Any, deep: bool = False) -> dict:
        seen: dict[Any, int] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            if isinstance(key, (str, int, float, bool)) and key in seen:
                raise _ConfigYAMLError(
                    f"line {key_node.start_mark.line + 1}: key {key!r} given twice (first on "
                    f"line {seen[key]})", "keep one of them")
            if isinstance(key, (str, int, float, bool)):
                seen[key] = key_node.start_mark.line + 1
        return super().construct_mapping(node, deep=deep)


class _ConfigYAMLError(Exception):
    """A config's YAML that is valid YAML but not taken: (problem, fix)."""


def read_config_yaml(path: str | Path) -> Any:
    """The YAML of a config file, read strictly (:class:`_StrictLoader`); the errors of
    :func:`load_config` (missing, unreadable, invalid) as one :class:`InputError`."""
    path = Path(path)
    try:
        return yaml.load(path.read_text(encoding="utf-8"), Loader=_StrictLoader)
    except _ConfigYAMLError as exc:
        raise InputError(path, None, *exc.args) from None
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


def check_finite(node: Any, path: str | Path | None = None, key: str = "") -> None:
    """Refuse NaN and infinite numbers anywhere in a config: NaN passes every ``minimum`` and
    ``maximum`` of the schema (each comparison with it is false), and no key of this config
    means infinity by a number (``null`` says "none")."""
    if isinstance(node, float) and not math.isfinite(node):
        raise InputError(path, key or "<top level>", f"{node} is not a finite number",
                         "write a finite number (or null where the key allows none)")
    if isinstance(node, dict):
        for k, v in node.items():
            check_finite(v, path, f"{key}.{k}" if key else str(k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            check_finite(v, path, f"{key}.{i}" if key else str(i))


#: Integers a config takes: below 2^31 (counts, sizes, seeds; numpy and the C kernels hold
#: them in 32 or 64 bits, and no key needs more).
MAX_CONFIG_INT = 2**31 - 1


def check_integers(node: Any, sch: dict, path: str | Path | None = None, key: str = "") -> None:
    """Refuse a float where the schema asks for an integer (JSON Schema counts 3.0 as an
    integer; the code that reads the key does not) and integers of 2^31 or more."""
    types = sch.get("type")
    ints = types == "integer" or (isinstance(types, list) and "integer" in types
                                  and "number" not in types)
    if isinstance(node, float) and ints:
        fix = f"write {int(node)}" if node.is_integer() else "write a whole number"
        raise InputError(path, key or "<top level>", f"{node!r} is not an integer", fix)
    if isinstance(node, int) and not isinstance(node, bool) and abs(node) > MAX_CONFIG_INT:
        raise InputError(path, key or "<top level>", f"{node} is too large",
                         f"give a value below {MAX_CONFIG_INT + 1:,}")
    if isinstance(node, dict):
        props = sch.get("properties", {})
        for k, v in node.items():
            check_integers(v, props.get(k, {}), path, f"{key}.{k}" if key else str(k))
    elif isinstance(node, list):
        items = sch.get("items", {}) if isinstance(sch.get("items"), dict) else {}
        for i, v in enumerate(node):
            check_integers(v, items, path, f"{key}.{i}" if key else str(i))


def check_config_file(config: dict[str, Any], path: str | Path | None) -> None:
    """What the workflow checks before Snakemake's schema validation: the file read strictly
    (no aliases, no key twice), every number finite, integers written as integers."""
    if path is not None:
        read_config_yaml(path)
    check_finite(config, path)
    check_integers(config, _schema(), path)


def validate_config(config: dict[str, Any], path: str | Path | None = None) -> dict[str, Any]:
    """Validate ``config``, fill defaults, and return it; errors name the offending key."""
    import jsonschema

    check_finite(config, path)
    check_integers(config, _schema(), path)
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
    data = read_config_yaml(path) or {}
    if not isinstance(data, dict):
        raise InputError(path, None, "the config must be a mapping of keys", "see config.yaml")
    return validate_config(data, path)


def _where(value: str, root: Path) -> str:
    """A config path as the user wrote it, with the folder it is read from when relative."""
    if Path(value).is_absolute():
        return value
    return f"{value} (in {Path.cwd() if root == Path('.') else root})"


def check_config_paths(
    config: dict[str, Any], path: str | Path | None = None, root: str | Path = "."
) -> None:
    """Check that every path of a validated config exists: ``captures`` and ``rig`` folders,
    ``rig_neutral`` inside the rig, ``marker_map`` (unless every actor folder has its own).

    Relative paths are read from ``root``, the study folder (``snakemake --directory``).

    Raises
    ------
    InputError
        Naming the config file and the key of the first missing path.
    """
    root = Path(root)
    captures = root / config["captures"]
    if not captures.is_dir():
        raise InputError(
            path, "captures", f"folder {_where(config['captures'], root)} not found",
            "set captures to the folder holding one sub-folder per actor",
        )
    rig = root / config["rig"]
    if not rig.is_dir():
        raise InputError(
            path, "rig", f"folder {_where(config['rig'], root)} not found",
            "set rig to the folder holding the neutral OBJ and one OBJ per blendshape",
        )
    if not (rig / config["rig_neutral"]).is_file():
        objs = sorted(p.name for p in rig.glob("*.obj"))
        raise InputError(
            path, "rig_neutral",
            f"{config['rig_neutral']!r} is not in the rig folder {config['rig']} "
            f"({len(objs)} OBJ files there: {objs[:5]}{' ...' if len(objs) > 5 else ''})",
            "set rig_neutral to the file name of the neutral mesh inside the rig folder",
        )
    if not (root / config["marker_map"]).is_file():
        actors = [p for p in captures.iterdir() if p.is_dir() and not p.name.startswith(".")]
        if not actors or not all((a / "marker_map.csv").is_file() for a in actors):
            raise InputError(
                path, "marker_map", f"file {_where(config['marker_map'], root)} not found",
                "set marker_map to your marker map CSV (start one with 'lsfcorpus "
                "map-markers'), or give every actor folder its own marker_map.csv",
            )
