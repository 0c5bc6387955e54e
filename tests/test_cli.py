"""The console script: one line per sub-command in ``f3rm-drake --help``, lazy imports of the commands."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

from f3rm_drake import cli


def _help(capsys, argv: list[str]) -> str:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    assert exit_info.value.code == 0
    return capsys.readouterr().out


def test_top_level_help_says_in_one_line_what_each_command_does(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "80")
    text = _help(capsys, ["--help"])
    assert "(see " not in text
    for name, (_, summary) in cli.COMMANDS.items():
        assert summary and "\n" not in summary, name
        assert re.search(rf"^ +{re.escape(name)} +{re.escape(summary)}$", text, re.MULTILINE), (name, text)


@pytest.mark.parametrize("name", list(cli.COMMANDS))
def test_each_command_describes_itself_with_its_summary(capsys, monkeypatch, name):
    monkeypatch.setenv("COLUMNS", "200")
    text = _help(capsys, [name, "--help"])
    assert f"\n{cli.COMMANDS[name][1]}\n" in text


def test_top_level_help_imports_no_command_module():
    code = ("import sys\nfrom f3rm_drake import cli\ntry:\n    cli.main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print(sorted(m for m in sys.modules if m.startswith('f3rm_drake.commands.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip().splitlines()[-1] == "[]"
