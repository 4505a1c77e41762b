"""``cspr train``'s options come from the fields of ``Args``: each flag parses to its field's type."""

from __future__ import annotations

import dataclasses
import typing

import pytest

from cspr_gym.cli import build_parser, main
from cspr_gym.commands.train import CHOICES, Args, _value_type, args_from_namespace

SAMPLE = {bool: None, int: "7", float: "0.25", str: "text"}


def _parse(*argv: str) -> Args:
    return args_from_namespace(build_parser().parse_args(["train", *argv]))


def test_every_field_parses_to_its_type() -> None:
    hints = typing.get_type_hints(Args)
    for f in dataclasses.fields(Args):
        kind = _value_type(hints[f.name])
        flag = "--" + f.name.replace("_", "-")
        if kind is bool:
            assert getattr(_parse(flag), f.name) is True
            assert getattr(_parse("--no-" + flag[2:]), f.name) is False
            continue
        text = CHOICES[f.name][-1] if f.name in CHOICES else SAMPLE[kind]
        value = getattr(build_parser().parse_args(["train", flag, text]), f.name)
        assert type(value) is kind, (f.name, value)


def test_defaults_are_the_dataclass_defaults() -> None:
    assert _parse() == Args()


def test_value_types_of_annotations() -> None:
    assert _value_type(int | None) is int
    assert _value_type(float) is float
    assert _value_type(str | None) is str
    with pytest.raises(TypeError, match="no command-line form"):
        _value_type(list[int])


def test_bad_values_are_usage_errors(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["train", "--seed", "zero"])
    assert exc.value.code == 2
    assert "--seed" in capsys.readouterr().err


def test_help_lists_every_field(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    out = capsys.readouterr().out
    for f in dataclasses.fields(Args):
        assert "--" + f.name.replace("_", "-") in out
