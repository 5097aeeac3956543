from dataclasses import dataclass

import pytest

from training.cli import dataclass_parser, field_docs


@dataclass
class Demo:
    steps: int = 10
    """optimiser steps"""
    lr: float = 1e-3
    """learning rate in 1/100 % units"""
    name: str = "run"
    quiet: bool = False


def test_one_flag_per_field_with_types_and_booleans():
    parser = dataclass_parser(Demo, "demo", "")
    args = parser.parse_args(["--steps", "3", "--lr", "0.5", "--quiet"])
    assert vars(args) == {"steps": 3, "lr": 0.5, "name": "run", "quiet": True}
    assert parser.parse_args(["--no-quiet"]).quiet is False
    with pytest.raises(SystemExit):
        parser.parse_args(["--steps", "many"])


def test_field_docs_become_help():
    assert field_docs(Demo) == {"steps": "optimiser steps", "lr": "learning rate in 1/100 % units"}
    text = dataclass_parser(Demo, "demo", "").format_help()
    assert "optimiser steps (default 10)" in text and "1/100 %" in text
