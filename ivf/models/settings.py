"""`--set NAME=VALUE` overrides of a network config (the paper's ablation switches and any other field).

    apply_settings(make_config("ivf", "small"), ["fusion=4", "input_mode=degraded", "peaks=2", "phase2_start=5"])

NAME is a field of the model's config dataclass, or `group.field` for a nested one (`corr.backbone`,
`concat.groups`); `peaks=K` sets K in the multi-peak stages of the cascade (Table 5). VALUE is parsed to the
field's type (int, float, bool, str, or comma-separated numbers for a tuple). A config is frozen, so the result
is a new, validated config; a bad name or value is a UserError naming the choices. The checkpoint stores the
whole config, so evaluation rebuilds the network that was trained.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import fields, is_dataclass, replace
from typing import Any

from ivf.errors import UserError
from ivf.models.configs import with_peaks


def parse_setting(text: str) -> tuple[str, str]:
    """'fusion=4' -> ('fusion', '4')."""
    name, sep, value = text.partition("=")
    if not sep or not name.strip() or not value.strip():
        raise UserError(f"--set {text!r}: expected NAME=VALUE, e.g. --set fusion=4")
    return name.strip(), value.strip()


def _convert(name: str, value: str, current: Any) -> Any:
    try:
        if isinstance(current, bool):
            low = value.lower()
            if low not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError
            return low in ("true", "1", "yes")
        if isinstance(current, int):
            return int(value)
        if isinstance(current, float):
            return float(value)
        if isinstance(current, tuple) and all(isinstance(v, (int, float)) for v in current):
            kind = float if any(isinstance(v, float) for v in current) else int
            return tuple(kind(v) for v in value.split(","))
        if isinstance(current, str) or current is None:
            return value
    except ValueError:
        pass
    raise UserError(f"--set {name}={value}: not a valid {type(current).__name__} (now {current!r})")


def _optional_example(annotation, value: str):
    """For a field now None: None when VALUE is 'none', else an example value of the annotation's first type
    ('int | None' -> 0) that `_convert` parses VALUE to (a plain string for other annotations)."""
    if value.lower() == "none":
        return None
    first = str(annotation).split("|")[0].strip()
    return {"int": 0, "float": 0.0, "bool": False}.get(first, "")


def _settable(config) -> list[str]:
    out = []
    for f in fields(config):
        sub = getattr(config, f.name)
        if is_dataclass(sub):
            out += [f"{f.name}.{g.name}" for g in fields(sub)]
        elif f.name != "cascade":
            out.append(f.name)
    return out + (["peaks"] if hasattr(config, "cascade") else [])


def apply_settings(config, settings: Sequence[str]):
    """A copy of `config` with each 'NAME=VALUE' applied in order (validated by the config's own checks)."""
    for text in settings:
        name, value = parse_setting(text)
        group, _, leaf = name.rpartition(".")
        if name == "peaks" and hasattr(config, "cascade"):
            config = replace(config, cascade=with_peaks(config.cascade, _convert(name, value, 1)))
            continue
        holder = getattr(config, group, None) if group else config
        known = is_dataclass(holder) and leaf in {f.name for f in fields(holder)} and name != "cascade"
        if not known or (not group and is_dataclass(getattr(config, leaf))):
            raise UserError(f"--set {name}: {type(config).__name__} has no such setting; choose one of "
                            f"{', '.join(_settable(config))}")
        current = getattr(holder, leaf)
        if current is None:  # an optional field ('int | None'): its annotation says what VALUE must be
            current = _optional_example(next(f.type for f in fields(holder) if f.name == leaf), value)
        new = None if current is None else _convert(name, value, current)
        config = replace(config, **{group: replace(holder, **{leaf: new})}) if group else replace(
            config, **{leaf: new})
    return config
