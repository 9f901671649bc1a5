"""Typed overrides of a run configuration: `--set train.learning_rate=1e-3 model.block_channels=16`.

A run is a preset (`inference.CONFIGS`) changed in a few fields. `parse_overrides` turns
`SECTION.FIELD=VALUE` strings into typed values, reading each field's type from its dataclass
(`model`: `nn.config.ModelConfig`, `train`: `inference.TrainConfig`, `cube`:
`radar.CubeConfig`): int, float, bool, str, a tuple of those (`3,3` or `(3, 3)`) and None
where the field is optional (`none`). An unknown section or field, or a value that does not
parse as the field's type, is refused with an `OverrideError` that names the key, the expected
type and the value; `apply_overrides` then builds the config, so the dataclasses' own checks
(a learning rate > 0, say) are reported against the key too.

`egovel_jax.train.train` records the overrides in the run's config.json (`"overrides"`), applies
a run's recorded overrides again when it is resumed, and refuses (`check_resume_overrides`) an
override that contradicts the configuration the run was trained with.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .checkpoint import ConfigMismatchError
from .inference import RunConfig, TrainConfig
from .nn.config import ModelConfig
from .radar import CubeConfig

SECTIONS: dict[str, type] = {"model": ModelConfig, "train": TrainConfig, "cube": CubeConfig}
_TRUE = ("true", "yes", "on", "1")
_FALSE = ("false", "no", "off", "0")
_NONE = ("none", "null")


class OverrideError(ValueError):
    """An override with an unknown key or a value that is not of the field's type."""


def parse_overrides(items: Sequence[str]) -> dict[str, Any]:
    """`["train.learning_rate=1e-3", ...]` -> `{"train.learning_rate": 0.001, ...}`, typed.

    Raises:
        OverrideError: not KEY=VALUE, an unknown key, a value not of the field's type, or one
            key given twice with different values.
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise OverrideError(
                f"--set {item!r}: expected SECTION.FIELD=VALUE (e.g. train.learning_rate=1e-3)"
            )
        value = parse_value(key, text.strip())
        if key in out and out[key] != value:
            raise OverrideError(f"--set {key} is given twice: {out[key]!r} and {value!r}")
        out[key] = value
    return out


def field_type(key: str) -> Any:
    """The type annotation of the config field a dotted key names (e.g. `train.beta` -> float)."""
    section, _, name = key.partition(".")
    if section not in SECTIONS or not name:
        raise OverrideError(
            f"--set {key}: unknown key; keys are SECTION.FIELD with SECTION one of "
            f"{sorted(SECTIONS)} (e.g. train.learning_rate)"
        )
    cls = SECTIONS[section]
    hints = typing.get_type_hints(cls)
    fields = [f.name for f in dataclasses.fields(cls)]
    if name not in fields:
        raise OverrideError(
            f"--set {key}: {cls.__name__} has no field {name!r}; its fields: {', '.join(fields)}"
        )
    return hints[name]


def parse_value(key: str, text: str) -> Any:
    """`text` parsed as the type of the field `key` names."""
    hint = field_type(key)
    try:
        return _parse(hint, text)
    except ValueError:
        raise OverrideError(
            f"--set {key}={text}: expected {_describe(hint)}, got {text!r}"
        ) from None


def _parse(hint: Any, text: str) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and text.lower() in _NONE:
            return None
        for option in (a for a in args if a is not type(None)):
            try:
                return _parse(option, text)
            except ValueError:
                continue
        raise ValueError(text)
    if origin is tuple:
        inner = text.strip()
        if inner[:1] in "([" and inner[-1:] in ")]":
            inner = inner[1:-1]
        parts = [p.strip() for p in inner.split(",") if p.strip()]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_parse(args[0], p) for p in parts)
        if len(parts) != len(args):
            raise ValueError(text)
        return tuple(_parse(a, p) for a, p in zip(args, parts, strict=True))
    if hint is bool:
        if text.lower() in _TRUE:
            return True
        if text.lower() in _FALSE:
            return False
        raise ValueError(text)
    if hint is int:
        return int(text)  # "1.5" and "1e3" are not ints: refused rather than truncated
    if hint is float:
        return float(text)
    if hint is str:
        if not text:
            raise ValueError(text)
        return text
    raise ValueError(f"fields of type {hint} cannot be overridden")


def _describe(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join("None" if a is type(None) else _describe(a) for a in args)
    if origin is tuple:
        return f"a tuple ({', '.join(_describe(a) for a in args)}), e.g. 3,3"
    if hint is bool:
        return "bool (true/false)"
    return getattr(hint, "__name__", str(hint))


def apply_overrides(run_config: RunConfig, overrides: Mapping[str, Any]) -> RunConfig:
    """`run_config` with the overridden fields replaced (values as `parse_overrides` gives them,
    or as config.json records them); the dataclasses' checks name the keys they refuse."""
    sections: dict[str, dict[str, Any]] = {}
    for key, value in overrides.items():
        field_type(key)  # an unknown key is refused here too (e.g. from a hand-edited file)
        section, _, name = key.partition(".")
        sections.setdefault(section, {})[name] = value
    changed = {}
    for section, fields in sections.items():
        try:
            changed[section] = dataclasses.replace(getattr(run_config, section), **fields)
        except (TypeError, ValueError) as e:
            keys = ", ".join(f"{section}.{k}={v!r}" for k, v in fields.items())
            raise OverrideError(f"--set {keys}: {e}") from None
    return dataclasses.replace(run_config, **changed)


def to_json(value: Any) -> Any:
    """An override's value as config.json stores it (tuples as lists)."""
    return list(value) if isinstance(value, tuple) else value


def check_resume_overrides(
    run_dir: str | Path,
    stored: Mapping[str, Any],
    overrides: Mapping[str, Any],
    *,
    allowed: Sequence[str] = (),
) -> None:
    """Refuse overrides that contradict the config a run was trained with.

    Args:
        run_dir: the run (named in the message).
        stored: its config dict (`inference.with_defaults` of config.json).
        overrides: what this resume asks for.
        allowed: keys that may differ (e.g. "train.epochs", to extend a run).

    Raises:
        ConfigMismatchError: naming each conflicting key, the recorded and the requested value.
    """
    conflicts = []
    for key, value in overrides.items():
        if key in allowed:
            continue
        section, _, name = key.partition(".")
        recorded = stored.get(section, {}).get(name, "<missing>")
        # config.json holds a tuple as a list, `with_defaults` gives it back as a tuple
        if to_json(value) != to_json(recorded):
            conflicts.append(f"  {key}: the run has {recorded!r}, --set asks for {value!r}")
    if conflicts:
        raise ConfigMismatchError(
            f"{run_dir}: a resumed run keeps the config it was trained with "
            f"({Path(run_dir) / 'config.json'}), and these overrides contradict it:\n"
            + "\n".join(conflicts)
            + "\ndrop them to resume, or start a new run in another --out"
        )
