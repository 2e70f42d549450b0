"""Console scripts: every declared script names a verb that runs its experiments module."""

from __future__ import annotations

import importlib
import re
import sys
from pathlib import Path

import pytest

from experiments import console

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def test_scripts_in_pyproject_resolve():
    section = PYPROJECT.read_text().split("[project.scripts]", 1)[1].split("\n[", 1)[0]
    scripts = dict(re.findall(r'^(\S+) = "([^"]+)"', section, re.M))
    assert scripts.pop("mcia") == "experiments.console:main"
    assert set(scripts) == {f"mcia-{verb}" for verb in console.VERBS}
    for name, target in scripts.items():
        module, func = target.split(":")
        assert callable(getattr(importlib.import_module(module), func)), name
    for module in console.VERBS.values():
        assert callable(importlib.import_module(f"experiments.{module}").main)


def test_unknown_verb_and_bad_flag_are_one_line(monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["mcia", "dance"])
    with pytest.raises(SystemExit) as stop:
        console.main()
    assert stop.value.code == 2 and "unknown verb 'dance'" in capsys.readouterr().err
    monkeypatch.setattr(sys, "argv", ["mcia-fetch-data", "--datasets", "boxing"])
    with pytest.raises(SystemExit) as stop:
        console.fetch_data()
    assert stop.value.code == 2 and "invalid choice: 'boxing'" in capsys.readouterr().err
